"""A 3D view of one fit: an interactive page (``view.html``) and a still (``mesh.png``).

``view.html`` is one self-contained, offline plotly page (plotly.js is embedded; no network): the
fitted mesh shaded, coloured by the per-vertex error when the truth is known, the observed point
cloud, and the mesh's vertices split into those the camera sees and those it does not.

The per-vertex error of an estimate ``v`` against the truth ``v*`` is the distance
``e_i = ||v_i - v*_i||`` (template units). A vertex is *visible* when it is a corner of a face
that the exact renderer (:func:`sft.render.raycast.raycast`) hits through some pixel of the
observation's camera (:func:`sft.geometry.surface.visible_vertices`); the others are occluded (or
outside the image).

``mesh.png`` shows the same mesh from three viewpoints, rendered off-screen by the exact renderer
(no display needed): the observation's camera, from above (world +z) and from the side.

A failed fit (a falsy :class:`~sft.FitResult`, or vertices that are not finite) is not shown: the
page and the still then hold the observation only, and say why.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import torch

from sft.camera import Camera
from sft.errors import InputError
from sft.geometry.surface import visible_vertices
from sft.io import atomic_write_text, read_json
from sft.observation import Observation
from sft.plotting import depth_image, new_figure, save_png
from sft.pointcloud import observed_points
from sft.render.raycast import raycast, render_template
from sft.render.shading import lambert
from sft.result import FitResult
from sft.template import Template

__all__ = ["VIEW_FILES", "view_figure", "view_fit", "write_view"]

VIEW_FILES = ("view.html", "mesh.png")
MAX_POINTS = 3000  # observed points drawn on the page (evenly subsampled)
DECIMALS = 4  # coordinates on the page are rounded to this many decimals (keeps the page small)
PANEL_SIZE = 320  # longer side of each panel of mesh.png, in pixels
_COLORSCALE = "Viridis"
_CMAP = "viridis"
_MESH_COLOUR = "#c8a27a"


def _estimate(template: Template, vertices) -> tuple[torch.Tensor | None, str]:
    """(V, 3) float32 CPU vertices to show, or None with the reason when the fit is not to be shown."""
    if isinstance(vertices, FitResult):
        if not vertices:
            return None, f"the fit failed: {vertices.message}" if vertices.message else "the fit failed"
        vertices = vertices.vertices
    verts = torch.as_tensor(vertices).detach().cpu().float()
    if verts.shape != (template.num_verts, 3):
        raise InputError(f"vertices must have shape ({template.num_verts}, 3) (the template's), got {tuple(verts.shape)}")
    if not torch.isfinite(verts).all():
        return None, "the estimate holds non-finite vertices"
    return verts, ""


def _errors(verts: torch.Tensor | None, truth, num_verts: int) -> np.ndarray | None:
    """(V,) per-vertex error ``||v_i - v*_i||``, or None without truth (or without an estimate)."""
    if truth is None:
        return None
    truth = torch.as_tensor(truth).detach().cpu().float()
    if truth.shape != (num_verts, 3):
        raise InputError(f"truth must have shape ({num_verts}, 3) (the template's vertices), got {tuple(truth.shape)}")
    if verts is None:
        return None
    return (verts - truth).norm(dim=-1).numpy().astype(np.float64)


def _rounded(values) -> list:
    return [round(float(x), DECIMALS) for x in np.asarray(values, dtype=np.float64).ravel()]


def _points(obs: Observation) -> np.ndarray:
    """(P, 3) observed points, at most MAX_POINTS of them, evenly spaced in the (sorted) cloud."""
    pts = observed_points(obs, normals=False).points.numpy()
    if len(pts) > MAX_POINTS:
        pts = pts[np.linspace(0, len(pts) - 1, MAX_POINTS).round().astype(np.int64)]
    return pts


def _camera_centre(camera: Camera) -> np.ndarray:
    """(3,) the first camera's centre in the world, float64."""
    return camera[0].to(dtype=torch.float64).center[0].cpu().numpy()


def view_figure(obs: Observation, template: Template, vertices, *, truth=None, title: str = ""):
    """The page's plotly ``Figure``: traces ``"fitted mesh"`` (Mesh3d), ``"observed points"``,
    ``"visible vertices"`` and ``"occluded vertices"`` (Scatter3d); a trace with nothing to show is
    left out (no depth: no points; a failed fit: no mesh, and the title says why).

    Args:
        obs: the observation that was fitted.
        template: the template (its faces).
        vertices: (V, 3) estimated vertices, or the :class:`~sft.FitResult`.
        truth: (V, 3) true vertices; the mesh is then coloured by the per-vertex error.
        title: the page's title.
    """
    import plotly.graph_objects as go

    verts, why = _estimate(template, vertices)
    err = _errors(verts, truth, template.num_verts)
    traces = []
    if verts is not None:
        v = verts.numpy()
        x, y, z = (_rounded(v[:, c]) for c in range(3))
        faces = template.faces.cpu().numpy()
        mesh = dict(x=x, y=y, z=z, i=faces[:, 0].tolist(), j=faces[:, 1].tolist(), k=faces[:, 2].tolist(),
                    name="fitted mesh", showlegend=True, flatshading=False,
                    lighting=dict(ambient=0.45, diffuse=0.7, specular=0.1, roughness=0.8),
                    hoverinfo="skip")
        if err is not None:
            mesh.update(intensity=_rounded(err), intensitymode="vertex", colorscale=_COLORSCALE, cmin=0.0,
                        cmax=round(max(float(err.max()), 1e-12), DECIMALS + 2),
                        colorbar=dict(title=dict(text="vertex error"), x=1.0, len=0.75))
        else:
            mesh.update(color=_MESH_COLOUR)
        traces.append(go.Mesh3d(**mesh))
    pts = _points(obs)
    if len(pts):
        traces.append(go.Scatter3d(x=_rounded(pts[:, 0]), y=_rounded(pts[:, 1]), z=_rounded(pts[:, 2]), mode="markers",
                                   name="observed points", hoverinfo="skip",
                                   marker=dict(size=1.5, color="#1f77b4", opacity=0.6)))
    if verts is not None:
        visible = _visible(obs, template, verts).numpy()
        for name, keep, marker in (
            ("visible vertices", visible, dict(size=2, color="#d62728", symbol="circle")),
            ("occluded vertices", ~visible, dict(size=2.5, color="#7f7f7f", symbol="circle-open")),
        ):
            vk = v[keep]
            traces.append(go.Scatter3d(x=_rounded(vk[:, 0]), y=_rounded(vk[:, 1]), z=_rounded(vk[:, 2]), mode="markers",
                                       name=name, marker=marker, hoverinfo="skip"))
    heading = " | ".join(t for t in (title, why) if t)
    fig = go.Figure(data=traces)
    eye = _scene_eye(obs, verts if verts is not None else (torch.from_numpy(pts) if len(pts) else None))
    fig.update_layout(
        title=dict(text=heading), template="plotly_white", margin=dict(l=0, r=0, t=40 if heading else 10, b=0),
        legend=dict(itemsizing="constant", x=0.01, y=0.99, xanchor="left", yanchor="top", bgcolor="rgba(255,255,255,0.6)"),
        scene=dict(aspectmode="data", xaxis_title="x", yaxis_title="y", zaxis_title="z",
                   camera=dict(up=dict(x=0, y=0, z=1), eye=eye)),
    )
    return fig


def _scene_eye(obs: Observation, verts: torch.Tensor | None) -> dict:
    """The page's initial viewpoint: from the observation's camera's side of the data."""
    d = np.array([1.25, 1.25, 1.25])
    if verts is not None and len(verts):
        lo, hi = verts.numpy().min(0), verts.numpy().max(0)
        d = _camera_centre(obs.camera) - (lo + hi) / 2
        if not np.linalg.norm(d) > 0:
            d = np.array([1.25, 1.25, 1.25])
    d = 3.2 * d / np.linalg.norm(d)  # far enough that the whole cloth is in view
    return dict(x=round(float(d[0]), 3), y=round(float(d[1]), 3), z=round(float(d[2]), 3))


def _visible(obs: Observation, template: Template, verts: torch.Tensor) -> torch.Tensor:
    """(V,) bool: vertices of the faces the exact renderer sees through the observation's camera."""
    face_ids = raycast(verts, template.faces, obs.camera[0]).face_ids
    return visible_vertices(face_ids, template.faces.cpu(), template.num_verts)


def _scaled_camera(camera: Camera, size: int) -> Camera:
    """The first camera of ``camera`` with its image scaled so that its longer side is ``size``
    (same pose and field of view; :meth:`Camera.scaled`, in float64)."""
    s = size / max(camera.width, camera.height)
    return camera[0].to(dtype=torch.float64).scaled(s, width=max(1, round(camera.width * s)),
                                                    height=max(1, round(camera.height * s))).to(dtype=torch.float32)


def _view_cameras(obs: Observation, verts: torch.Tensor) -> list[tuple[str, Camera]]:
    """The observation's camera, one from above and one from the side, framing ``verts``'s bounding sphere."""
    main = _scaled_camera(obs.camera, PANEL_SIZE)
    w, h = main.width, main.height
    v = verts.double().numpy()
    lo, hi = v.min(0), v.max(0)
    centre = (lo + hi) / 2
    radius = float(np.linalg.norm(hi - lo) / 2) or 1.0
    fov = 40.0
    half = math.atan(math.tan(math.radians(fov) / 2) * min(w, h) / max(w, h)) if w > h else math.radians(fov) / 2
    dist = 1.05 * radius / math.sin(half)
    # From the side: horizontally, at right angles to the camera's view, a little above the cloth.
    view = centre - _camera_centre(obs.camera)
    horizontal = np.array([view[0], view[1], 0.0])
    horizontal = horizontal / np.linalg.norm(horizontal) if np.linalg.norm(horizontal) > 1e-9 else np.array([0.0, 1.0, 0.0])
    side = np.cross(horizontal, [0.0, 0.0, 1.0])
    side = side + np.array([0.0, 0.0, math.tan(math.radians(12.0))])
    side = side / np.linalg.norm(side)
    above = Camera.look_at(eye=(centre + dist * np.array([0.0, 0.0, 1.0])).tolist(), target=centre.tolist(),
                           up=tuple(horizontal.tolist()), width=w, height=h, fov_deg=fov)
    beside = Camera.look_at(eye=(centre + dist * side).tolist(), target=centre.tolist(), up=(0.0, 0.0, 1.0),
                            width=w, height=h, fov_deg=fov)
    return [("camera", main), ("above", above), ("side", beside)]


def _panel(template: Template, camera: Camera, verts: torch.Tensor, err: np.ndarray | None, vmax: float) -> np.ndarray:
    """(H, W, 3) float image: the textured mesh shaded, or its shaded error colours; white background."""
    from matplotlib import colormaps

    out = render_template(template, camera, verts)
    mask = out.mask[0, 0].numpy()
    if err is None:
        rgb = out.rgb[0].permute(1, 2, 0).numpy()
    else:
        fid = out.face_ids[0, 0].numpy()
        bary = out.bary[0].permute(1, 2, 0).numpy()  # (H, W, 3)
        corners = template.faces.cpu().numpy()[np.where(mask, fid, 0)]  # (H, W, 3)
        e = (bary * err[corners]).sum(-1)
        albedo = colormaps[_CMAP](np.clip(e / vmax, 0.0, 1.0))[..., :3]
        normals = out.normals[0].permute(1, 2, 0)
        rgb = lambert(torch.from_numpy(albedo).float(), normals).numpy()
    return np.where(mask[..., None], np.clip(rgb, 0.0, 1.0), 1.0)


def _still(path: Path, obs: Observation, template: Template, verts: torch.Tensor | None, err: np.ndarray | None,
           title: str, why: str) -> Path:
    fig, axes = new_figure(1, 3, figsize=(12, 4.4))
    fig.subplots_adjust(left=0.01, right=0.91 if err is not None else 0.99, bottom=0.02, top=0.86, wspace=0.04)
    if verts is None:
        if obs.has_rgb:
            axes[0].imshow(obs.rgb.permute(1, 2, 0).clamp(0, 1).cpu().numpy())
            axes[0].set_title("observed")
        else:
            axes[0].imshow(depth_image(obs.depth[0]))
            axes[0].set_title("observed depth (no RGB)")
        for ax in axes[1:]:
            ax.text(0.5, 0.5, f"no estimate:\n{why}", ha="center", va="center", wrap=True, transform=ax.transAxes)
    else:
        vmax = max(float(err.max()), 1e-12) if err is not None else 1.0
        for ax, (name, camera) in zip(axes, _view_cameras(obs, verts), strict=True):
            ax.imshow(_panel(template, camera, verts, err, vmax))
            ax.set_title(name)
        if err is not None:
            from matplotlib.cm import ScalarMappable
            from matplotlib.colors import Normalize

            bar = fig.colorbar(ScalarMappable(Normalize(0.0, vmax), cmap=_CMAP), cax=fig.add_axes((0.925, 0.1, 0.012, 0.7)))
            bar.set_label("vertex error")
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    heading = " | ".join(t for t in (title, why) if t)
    if heading:
        fig.suptitle(heading)
    return save_png(fig, path)


def write_view(out: str | os.PathLike, obs: Observation, template: Template, vertices, *, truth=None,
               title: str = "") -> dict[str, Path]:
    """Write ``view.html`` (interactive, offline) and ``mesh.png`` (three viewpoints) into ``out``.

    Args:
        out: the folder (made when missing).
        obs: the observation that was fitted.
        template: the template (its faces, UVs and texture).
        vertices: (V, 3) estimated vertices, or the :class:`~sft.FitResult` (a failed one is not shown).
        truth: (V, 3) true vertices; the mesh is then coloured by the per-vertex error.
        title: a heading for both.

    Returns:
        ``{"view.html": path, "mesh.png": path}``.

    Raises:
        InputError: ``vertices`` or ``truth`` not of shape (V, 3).
    """
    import plotly.io as pio

    out = Path(out)
    verts, why = _estimate(template, vertices)
    err = _errors(verts, truth, template.num_verts)
    fig = view_figure(obs, template, vertices, truth=truth, title=title)
    html = pio.to_html(fig, include_plotlyjs=True, full_html=True, div_id="sft-view",
                       config={"displaylogo": False, "responsive": True})
    paths = {"view.html": atomic_write_text(out / "view.html", html)}
    paths["mesh.png"] = _still(out / "mesh.png", obs, template, verts, err, title, why)
    return paths


def view_fit(fit_dir: str | os.PathLike) -> Path:
    """The path of ``fit_dir``'s ``view.html``, written first from ``mesh.obj`` and the fitted
    observation (with the error colours when that folder holds ``gt_mesh.obj``) when missing.

    The observation is ``fit_dir/observation`` when there (a fit of a camera's files, whose
    ``mesh.obj`` is in metres: it is brought back to template units by ``metres_per_unit``), else
    the folder named by ``result.json``'s ``"observation"``.

    Raises:
        InputError: ``fit_dir`` holds no fit (no ``result.json``), or its files or observation are
            missing or unusable; nothing is written then.
    """
    fit_dir = Path(fit_dir)
    record_path = fit_dir / "result.json"
    if not record_path.is_file():
        raise InputError(f"{fit_dir}: no fit here (expected result.json and mesh.obj, as `sft fit` writes)")
    page = fit_dir / "view.html"
    if page.is_file():
        return page
    record = read_json(record_path, "fit record")
    if not isinstance(record, dict):
        raise InputError(f"{record_path}: expected a JSON object, got {type(record).__name__}")
    mesh_path = fit_dir / "mesh.obj"
    if not mesh_path.is_file():
        raise InputError(f"{fit_dir}: result.json but no mesh.obj; rerun `sft fit`")
    if (fit_dir / "observation").is_dir():
        obs_dir = fit_dir / "observation"
    elif isinstance(record.get("observation"), str):
        obs_dir = Path(record["observation"])
    else:
        raise InputError(f"{record_path}: names no observation folder (key 'observation') and {fit_dir / 'observation'} is missing")
    obs = Observation.load(obs_dir)
    mesh = Template.load(mesh_path)
    verts = mesh.verts
    if record.get("mesh_units") == "metres":
        mpu = record.get("metres_per_unit")
        if isinstance(mpu, bool) or not isinstance(mpu, (int, float)) or not (math.isfinite(mpu) and mpu > 0):
            raise InputError(f"{record_path}: metres_per_unit must be a positive number, got {mpu!r}")
        verts = verts / mpu
    truth = None
    if (obs_dir / "gt_mesh.obj").is_file():
        gt = Template.load(obs_dir / "gt_mesh.obj").verts
        truth = gt if gt.shape == verts.shape else None
    method = str(record.get("method", "fit"))
    message = str(record.get("message") or "")
    success = record.get("success") is not False
    estimate = FitResult(verts, method, success=success, message=message)
    title = f"{method}: {message}" if success and message else method
    write_view(fit_dir, obs, mesh.with_verts(verts), estimate, truth=truth, title=title)
    return page
