"""Rigid baselines: the flat template placed at the observed pose, and rigid ICP.

``template``: the rest template lying flat on the table, turned and moved so that its centroid and
principal axes match those of the observed cloth's footprint (the observed points dropped onto the
table plane, or the mask's rays cut with the table when depth is missing).

``rigid-icp``: Open3D point-to-point ICP of the template's surface to the observed points, started
from that placement under each of the rectangle's four symmetries (identity, half-turn about the
normal, and the two flips that turn the cloth face down), keeping the candidate whose exact render
agrees best with the observation (geometry, then colour, which tells the flips apart).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from sft.errors import InputError
from sft.classical.settings import RigidIcpSettings, TemplateSettings
from sft.observation import Observation
from sft.result import FitResult
from sft.template import Template

__all__ = ["footprint", "flat_placements", "render_score", "rigid_icp_candidates", "estimate_template", "estimate_rigid_icp"]


def footprint(obs: Observation) -> np.ndarray:
    """(P, 2) table-plane points (world x, y) covering the observed cloth uniformly in area.

    The observed points (or, without depth, the mask pixels' rays cut with the table plane z = 0)
    are dropped onto the table. Pixels are dense near the camera and sparse far from it, so their
    raw centroid is pulled towards the camera; the points are therefore binned on a grid a little
    coarser than the farthest pixel's footprint and the occupied cells returned instead.
    """
    from sft.pointcloud import observed_points

    cam = obs.camera.to(dtype=torch.float64)
    pts = observed_points(obs, normals=False).points.double()
    if len(pts) < 3:
        ys, xs = torch.nonzero(obs.mask[0].cpu(), as_tuple=True)
        if len(xs) < 3:
            raise InputError("the observation's mask is empty: nothing to place the template on")
        pix = torch.stack([xs, ys], -1).double()[None]
        near = cam.unproject(pix, torch.ones(1, len(xs), dtype=torch.float64))[0]
        centre = cam.center[0]
        ray = near - centre
        t = (-centre[2] / ray[:, 2]).clamp(min=0)
        pts = centre + t[:, None] * ray
    xy = pts[:, :2].numpy()
    distance = float((pts - cam.center[0]).norm(dim=-1).max())
    focal = float(cam.intrinsics[0, 0, 0].clamp(max=cam.intrinsics[0, 1, 1]))
    cell = 2.0 * distance / focal  # two pixel footprints at the farthest point
    cells = np.unique(np.floor(xy / cell).astype(np.int64), axis=0)
    return (cells + 0.5) * cell


def _principal_frame(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    centroid = points.mean(0)
    cov = np.cov((points - centroid).T)
    evals, evecs = np.linalg.eigh(cov)
    major = evecs[:, np.argmax(evals)]
    return centroid, major


def flat_placements(obs: Observation, template: Template) -> list[torch.Tensor]:
    """The flat template (4 candidates, (V, 3) each) matching the footprint's centroid and major axis.

    Candidates: the rectangle's symmetries. The first keeps the template face up with its long side
    along the footprint's major axis.
    """
    pts = footprint(obs)
    centroid, major = _principal_frame(pts)
    rest = template.verts.double()
    rest_xy = rest[:, :2].numpy()
    rest_c, rest_major = _principal_frame(rest_xy)
    angle = math.atan2(major[1], major[0]) - math.atan2(rest_major[1], rest_major[0])
    local = rest - torch.tensor([rest_c[0], rest_c[1], 0.0], dtype=torch.float64)
    # Symmetries of the rectangle, in the template's own principal frame.
    a = math.atan2(rest_major[1], rest_major[0])
    to_frame = _rot_z(-a)
    candidates = []
    for flip in (np.diag([1.0, 1.0, 1.0]), np.diag([-1.0, -1.0, 1.0]), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0])):
        sym = to_frame.T @ flip @ to_frame
        rot = _rot_z(angle) @ sym
        v = local @ torch.from_numpy(rot.T) + torch.tensor([centroid[0], centroid[1], 0.0], dtype=torch.float64)
        candidates.append(v.float())
    return candidates


def _rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def render_score(verts: torch.Tensor, template: Template, obs: Observation) -> float:
    """Lower is better: silhouette and depth disagreement plus the low-pass RGB difference.

    The RGB is blurred first (sigma 3 px) so that the texture's coarse colour field, not its fine
    grain (noise after any misregistration), decides between symmetric candidates. A depth-only
    observation has no RGB term: candidates that differ only in which way round the texture lies
    then score alike (up to the render's sampling), and the choice among them is arbitrary.
    """
    import cv2

    from sft.render.raycast import render_template

    r = render_template(template, obs.camera, verts)
    om, em = obs.mask[0].cpu(), r.mask[0, 0]
    iou = float((om & em).sum() / (om | em).sum().clamp(min=1))
    both = (om & em).numpy()
    if not obs.has_rgb:
        rgb = 0.0
    elif both.any():
        blur = lambda img: cv2.GaussianBlur(img.permute(1, 2, 0).numpy(), (0, 0), 3.0)  # noqa: E731
        rgb = float(np.abs(blur(r.rgb[0]) - blur(obs.rgb.cpu())).mean(-1)[both].mean())
    else:
        rgb = 1.0
    valid = torch.from_numpy(both) & (obs.depth[0].cpu() > 0)
    depth = float((r.depth[0, 0] - obs.depth[0].cpu()).abs()[valid].mean()) / template.shorter_side if valid.any() else 1.0
    return (1.0 - iou) + rgb + depth


def _no_colour(obs: Observation) -> str:
    """The note a depth-only observation adds to a placement's message."""
    return "" if obs.has_rgb else " (depth only: no colour to tell which way round the texture lies)"


def estimate_template(obs: Observation, template: Template, settings: TemplateSettings | None = None) -> FitResult:
    """Place the flat template face up; of the two half-turns keep the one whose render matches best.

    (Face-down candidates are left to ``rigid-icp``: on a flat placement the colour cue alone picks
    them wrongly about as often as rightly.)
    """
    candidates = flat_placements(obs, template)[:2]
    scores = [render_score(v, template, obs) for v in candidates]
    best = int(np.argmin(scores))
    return FitResult(vertices=candidates[best], method="template", message="flat template at the observed pose" + _no_colour(obs),
                     info={"candidate": best, "scores": scores})


def estimate_rigid_icp(obs: Observation, template: Template, settings: RigidIcpSettings | None = None) -> FitResult:
    """Rigid ICP of the template onto the back-projected depth, from each flat placement
    (:class:`~sft.classical.settings.RigidIcpSettings`). Without depth the result fails and says so."""
    from sft.pointcloud import observed_points

    s = RigidIcpSettings() if settings is None else settings

    observed = observed_points(obs, normals=False)
    if len(observed) < 10:
        return FitResult(vertices=template.verts.clone(), method="rigid-icp", success=False,
                         message=f"too few observed points with valid depth ({len(observed)}); rigid ICP needs depth")
    results = rigid_icp_candidates(obs, template, observed.points, max_distance=s.max_distance, iterations=s.iterations,
                                   surface_points=s.surface_points)
    scores = [render_score(v, template, obs) for v, _, _ in results]
    best = int(np.argmin(scores))
    v, fitness, rmse = results[best]
    return FitResult(vertices=v, method="rigid-icp", message=f"ICP fitness {fitness:.3f}, inlier rmse {rmse:.4f}" + _no_colour(obs),
                     info={"candidate": best, "fitness": fitness, "inlier_rmse": rmse, "scores": scores,
                           "observed_points": len(observed)})


def rigid_icp_candidates(
    obs: Observation, template: Template, points: torch.Tensor, *, max_distance: float | None = None,
    iterations: int = 50, surface_points: int = 4000,
) -> list[tuple[torch.Tensor, float, float]]:
    """Rigid ICP from each of :func:`flat_placements`: a list of ((V, 3) vertices, fitness, inlier rmse).

    ``points`` (P, 3) are the observed world points (at least a few).
    """
    from sft._open3d import o3d
    from sft.geometry.surface import sample_surface

    max_distance = 0.25 * template.shorter_side if max_distance is None else float(max_distance)
    # Open3D's legacy ICP: faster here than the tensor-API version for these sizes.
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.double().numpy()))
    results = []
    for k, start in enumerate(flat_placements(obs, template)):
        source_pts = sample_surface(start, template.faces, surface_points, seed=k)
        source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source_pts.double().numpy()))
        # Observed points -> template: every observed point must be explained; the template may be
        # partly hidden, so matching the other way would pull it onto the visible part.
        reg = o3d.pipelines.registration.registration_icp(
            target, source, max_distance, np.eye(4),
            o3d.pipelines.registration.TransformationEstimationPointToPoint(),
            o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=iterations),
        )
        inv = np.linalg.inv(np.asarray(reg.transformation))  # maps the template onto the observation
        v = start.double() @ torch.from_numpy(inv[:3, :3].T) + torch.from_numpy(inv[:3, 3])
        results.append((v.float(), float(reg.fitness), float(reg.inlier_rmse)))
    return results
