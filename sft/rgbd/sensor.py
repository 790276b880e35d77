"""A simulated RGB-D sensor: realistic colour + 16-bit depth of a cloth on a table, with a distractor.

The scene (:mod:`sft.rgbd.sensor_scene`, template units, z up, the table top at z = 0): the cloth
at ``verts``, double-sided and textured; a table with a wood grain under it; a red box standing
beside the cloth, inside the camera's view.

Everything is ray cast exactly (Open3D ``RaycastingScene``, one ray per pixel centre with camera-frame
direction ``K^-1 [x, y, 1]^T``, so the hit distance is the z-depth, as in
:mod:`sft.render.raycast`), then scaled to metres by ``metres_per_unit``; the camera's translation
scales likewise and the intrinsics are unchanged. The sensor then degrades the exact z-depth
(:mod:`sft.rgbd.sensor_noise`: flying pixels at depth edges, noise growing as ``z^2``, holes at
grazing angles and beyond the range, quantization, blob-shaped dropouts), each effect drawn from
its own stream of one seed.

Colour is Lambert shading (:func:`sft.render.shading.lambert`, as in the exact renderer) of the
texture, the wood or the box colour, a dim grey where nothing is hit, plus Gaussian noise of
``rgb_noise`` 8-bit levels.

:func:`save_sensor_view` writes what a real camera gives (``rgb.png``, 16-bit ``depth.png``, Open3D
``intrinsics.json``) and the truth (``truth.json``, ``labels.png``) beside it.
"""

from __future__ import annotations

import math
import numbers
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from sft._open3d import o3d
from sft.camera import Camera
from sft.errors import InputError
from sft.io import atomic_write_image, atomic_write_json
from sft.render.raycast import camera_rays, facing_normals, hit_uvs
from sft.render.shading import DEFAULT_AMBIENT, DEFAULT_LIGHT, lambert
from sft.rgbd.sensor_noise import SensorModel, degrade_depth
from sft.rgbd.sensor_scene import (
    DISTRACTOR_RGB,
    DISTRACTOR_SIZE,
    LABELS,
    TABLE_DEPTH,
    TABLE_FACTOR,
    box_bounds,
    place_distractor,
    raycasting_scene,
    wood,
)
from sft.template import Template
from sft.texture import sample_texture

__all__ = ["LABELS", "SensorModel", "SensorView", "render_sensor_view", "save_sensor_view"]

_BACKGROUND_RGB = (0.18, 0.18, 0.20)


@dataclass(frozen=True)
class SensorView:
    """One simulated RGB-D frame and its truth.

    Attributes:
        rgb: (H, W, 3) uint8 colour.
        depth: (H, W) uint16, metres x ``depth_scale``; 0 = invalid.
        intrinsics: (3, 3) float64, pixels.
        world_to_camera: (4, 4) float64 rigid transform, metres (the truth; a real user would not have it).
        cloth_mask: (H, W) bool, where the cloth is the first surface hit (truth, holes included).
        depth_scale: depth value per metre.
        labels: (H, W) uint8, what each ray hits first (:data:`LABELS`).
        cloth_verts: (V, 3) float64 cloth vertices in metres, world frame.
        metres_per_unit: the scale from template units to metres.
        distractor_box: (2, 3) float64 min and max corners of the box in metres, or None.
    """

    rgb: np.ndarray
    depth: np.ndarray
    intrinsics: np.ndarray
    world_to_camera: np.ndarray
    cloth_mask: np.ndarray
    depth_scale: float
    labels: np.ndarray | None = None
    cloth_verts: np.ndarray | None = None
    metres_per_unit: float | None = None
    distractor_box: np.ndarray | None = None

    @property
    def depth_m(self) -> np.ndarray:
        """(H, W) float64 depth in metres, 0 = invalid."""
        return self.depth.astype(np.float64) / self.depth_scale

    def camera(self) -> Camera:
        """The :class:`~sft.Camera` of this view, in metres (with the true extrinsics)."""
        h, w = self.depth.shape
        return Camera(torch.from_numpy(self.intrinsics), torch.from_numpy(self.world_to_camera), width=w, height=h)


def render_sensor_view(
    template: Template,
    verts,
    camera: Camera,
    *,
    metres_per_unit: float = 0.1,
    table: bool = True,
    table_size: tuple[float, float] | None = None,
    table_centre: tuple[float, float] | None = None,
    distractor: bool = True,
    distractor_size: tuple[float, float, float] | None = None,
    distractor_position: tuple[float, float] | None = None,
    sensor: SensorModel = SensorModel(),
    seed: int = 0,
) -> SensorView:
    """Simulate what an RGB-D camera sees of the cloth ``verts`` lying on a table.

    Args:
        template: the cloth (faces, UVs and texture).
        verts: (V, 3) deformed cloth vertices in template units (torch or numpy), V = template's.
        camera: one camera in template units (OpenCV convention).
        metres_per_unit: metres per template unit, > 0 (0.1: the 4 x 6 template is a 0.4 x 0.6 m towel).
        table: put the table in the scene.
        table_size: (x, y) extent of the table in units; default 4 x the cloth's larger extent, square.
        table_centre: (x, y) centre of the table in units; default the centre of the cloth's extent
            (give it, with ``table_size`` and ``distractor_position``, to keep the scene still over
            the frames of a sequence).
        distractor: put the box in the scene.
        distractor_size: (x, y, z) extent of the box in units; default (0.8, 0.8, 1.0).
        distractor_position: (x, y) centre of the box's footprint in units; default drawn from ``seed``
            beside the cloth and inside the view.
        sensor: the :class:`SensorModel`.
        seed: seed of the layout and of every sensor effect; the same seed gives the same bytes.

    Returns:
        :class:`SensorView`, in metres.
    """
    verts_np = _check_inputs(template, verts, camera, sensor, seed)
    mpu = _positive(metres_per_unit, "metres_per_unit")
    lo, hi = verts_np.min(0), verts_np.max(0)
    centre = 0.5 * (lo[:2] + hi[:2]) if table_centre is None else _finite(table_centre, 2, "table_centre")
    if table_size is None:
        side = TABLE_FACTOR * float(max(hi[0] - lo[0], hi[1] - lo[1], template.shorter_side))
        table_size = (side, side)
    table_size = _sizes(table_size, 2, "table_size")
    box_size = _sizes(DISTRACTOR_SIZE if distractor_size is None else distractor_size, 3, "distractor_size")
    if distractor_position is not None:
        distractor_position = _finite(distractor_position, 2, "distractor_position")

    seeds = np.random.SeedSequence(int(seed)).spawn(5)
    rng_layout, rng_flying, rng_noise, rng_missing, rng_rgb = (np.random.default_rng(s) for s in seeds)
    k = camera.intrinsics[0].double().numpy()
    w2c = camera.world_to_camera[0].double().numpy()
    h, w = camera.height, camera.width

    # ---------------------------------------------------------------- the scene, in template units
    box = None
    if distractor:
        z0 = -TABLE_DEPTH if table else 0.0
        if distractor_position is None:
            distractor_position = place_distractor(rng_layout, lo, hi, centre, table_size, box_size, z0, k, w2c, w, h)
        box = box_bounds(distractor_position, box_size, z0)
    scene, ids = raycasting_scene(verts_np, template.faces.cpu().numpy(), table=(centre, table_size) if table else None, box=box)

    # ---------------------------------------------------------------- exact images
    hits = _cast(scene, ids, camera, w2c)
    rgb = _colour(template, hits, (h, w), rgb_noise=sensor.rgb_noise, rng=rng_rgb)

    # ---------------------------------------------------------------- the sensor's depth
    z = np.where(hits.hit, hits.t * mpu, 0.0).reshape(h, w)
    depth = degrade_depth(z, hits.hit.reshape(h, w), hits.cos.reshape(h, w), focal=0.5 * (k[0, 0] + k[1, 1]),
                          sensor=sensor, rng_flying=rng_flying, rng_noise=rng_noise, rng_missing=rng_missing)

    w2c_m = w2c.copy()
    w2c_m[:3, 3] *= mpu
    labels = hits.labels.reshape(h, w)
    return SensorView(
        rgb=rgb,
        depth=depth,
        intrinsics=k.copy(),
        world_to_camera=w2c_m,
        cloth_mask=labels == LABELS["cloth"],
        depth_scale=float(sensor.depth_scale),
        labels=labels,
        cloth_verts=verts_np * mpu,
        metres_per_unit=mpu,
        distractor_box=None if box is None else box * mpu,
    )


def _check_inputs(template, verts, camera, sensor, seed) -> np.ndarray:
    """The (V, 3) float64 vertices, after checking every argument of :func:`render_sensor_view`
    but the sizes.

    Raises:
        TypeError: an argument of the wrong type. ValueError: a batch of cameras, a negative or
            non-integer seed, vertices of another shape than (V, 3) or not finite.
    """
    if not isinstance(template, Template):
        raise TypeError(f"template must be an sft.Template, got {type(template).__name__}")
    if not isinstance(camera, Camera):
        raise TypeError(f"camera must be an sft.Camera, got {type(camera).__name__}")
    if len(camera) != 1:
        raise ValueError(f"camera must hold one camera, got a batch of {len(camera)}")
    if not isinstance(sensor, SensorModel):
        raise TypeError(f"sensor must be a SensorModel, got {type(sensor).__name__}")
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if isinstance(verts, torch.Tensor):
        verts_np = verts.detach().cpu().double().numpy()
    elif isinstance(verts, np.ndarray):
        verts_np = verts.astype(np.float64)
    else:
        raise TypeError(f"verts must be a torch.Tensor or numpy array, got {type(verts).__name__}")
    if verts_np.shape != (template.num_verts, 3):
        raise ValueError(f"verts must have shape ({template.num_verts}, 3) like the template, got {verts_np.shape}")
    if not np.isfinite(verts_np).all():
        raise ValueError("verts must be finite")
    return verts_np


@dataclass(frozen=True)
class _Hits:
    """What each pixel's ray (N = H W, row-major) hits first.

    Attributes:
        t: (N,) float64 hit distance along the ray, the z-depth in template units (inf: a miss).
        hit: (N,) bool, ``t`` finite.
        labels: (N,) uint8 :data:`LABELS` of the geometry hit.
        primitive_ids: (N,) triangle index within that geometry. primitive_uvs: (N, 2) barycentrics.
        normals: (N, 3) camera-frame normals turned towards the camera (0 for a miss).
        cos: (N,) ``|cos|`` of the angle between the normal and the ray.
        points: (N, 3) world hit points, template units (the camera centre for a miss).
    """

    t: np.ndarray
    hit: np.ndarray
    labels: np.ndarray
    primitive_ids: np.ndarray
    primitive_uvs: np.ndarray
    normals: np.ndarray
    cos: np.ndarray
    points: np.ndarray


def _cast(scene, ids: dict, camera: Camera, w2c: np.ndarray) -> _Hits:
    """Cast one ray per pixel centre of ``camera`` (its (4, 4) ``w2c``) into ``scene``."""
    h, w = camera.height, camera.width
    rays, d_cam, rot = camera_rays(camera, 0)
    eye = -(rot.T @ w2c[:3, 3])
    hit = scene.cast_rays(o3d.core.Tensor(np.ascontiguousarray(rays, dtype=np.float32)))
    t = hit["t_hit"].numpy().astype(np.float64)
    hit_any = np.isfinite(t)
    gid = hit["geometry_ids"].numpy().astype(np.int64)
    labels = np.zeros(h * w, np.uint8)
    for geometry, label in ids.items():
        labels[hit_any & (gid == geometry)] = label
    n_cam = facing_normals(hit, d_cam, rot)
    cos = np.abs(np.einsum("ij,ij->i", n_cam, d_cam)) / np.linalg.norm(d_cam, axis=1)
    points = eye + np.where(hit_any, t, 0.0)[:, None] * (d_cam @ rot)
    return _Hits(t=t, hit=hit_any, labels=labels, primitive_ids=hit["primitive_ids"].numpy(),
                 primitive_uvs=hit["primitive_uvs"].numpy(), normals=n_cam, cos=cos, points=points)


def _colour(template: Template, hits: _Hits, shape: tuple[int, int], *, rgb_noise: float, rng: np.random.Generator) -> np.ndarray:
    """(H, W, 3) uint8 colour: the albedo (the texture at the cloth's hit UVs, the wood grain, the
    box's red; a dim grey where nothing is hit) Lambert-shaded where a ray hits, plus Gaussian noise
    of ``rgb_noise`` 8-bit levels drawn from ``rng``."""
    h, w = shape
    albedo = np.broadcast_to(np.array(_BACKGROUND_RGB), (h * w, 3)).copy()
    cloth = hits.labels == LABELS["cloth"]
    if cloth.any():
        bary = hits.primitive_uvs.astype(np.float64)[cloth]
        faces = template.faces.cpu().numpy().astype(np.uint32)
        tri = faces[hits.primitive_ids[cloth].astype(np.int64)].astype(np.int64)
        uv_hit = hit_uvs(bary, tri, template.uvs.double().numpy())
        albedo[cloth] = sample_texture(template.texture_tensor(), torch.from_numpy(uv_hit).float()[None])[0].double().numpy()
    on_table = hits.labels == LABELS["table"]
    albedo[on_table] = wood(hits.points[on_table, 0], hits.points[on_table, 1], template.shorter_side)
    albedo[hits.labels == LABELS["distractor"]] = DISTRACTOR_RGB
    shaded = lambert(torch.from_numpy(albedo), torch.from_numpy(hits.normals), light=DEFAULT_LIGHT, ambient=DEFAULT_AMBIENT).numpy()
    rgb = np.where(hits.hit[:, None], shaded, albedo).reshape(h, w, 3) * 255.0
    if rgb_noise > 0:
        rgb = rgb + rng.normal(0.0, rgb_noise, rgb.shape)
    return np.clip(np.round(rgb), 0, 255).astype(np.uint8)


def save_sensor_view(view: SensorView, folder: str | os.PathLike, *, overwrite: bool = False) -> Path:
    """Write ``view`` to ``folder`` as a camera would, plus the truth; returns the folder.

    Files: ``rgb.png`` (8-bit RGB), ``depth.png`` (16-bit, metres x ``depth_scale``),
    ``intrinsics.json`` (Open3D ``PinholeCameraIntrinsic``: ``width``, ``height``, column-major
    ``intrinsic_matrix``; :meth:`sft.Camera.load` reads it), ``truth.json`` (``world_to_camera`` in
    metres, ``metres_per_unit``, ``depth_scale``, ``cloth_verts`` in metres, ``distractor_box``) and
    ``labels.png`` (8-bit :data:`LABELS`).

    Raises:
        InputError: a file exists and ``overwrite`` is False (nothing is written then).
    """
    if not isinstance(view, SensorView):
        raise TypeError(f"view must be a SensorView, got {type(view).__name__}")
    folder = Path(folder)
    names = ("rgb.png", "depth.png", "intrinsics.json", "truth.json", "labels.png")
    if not overwrite:
        for name in names:
            if (folder / name).exists():
                raise InputError(f"{folder / name}: already exists; pass overwrite=True to replace it")
    h, w = view.depth.shape
    labels = view.labels if view.labels is not None else view.cloth_mask.astype(np.uint8) * LABELS["cloth"]
    atomic_write_image(folder / "rgb.png", view.rgb)
    atomic_write_image(folder / "depth.png", view.depth.astype(np.uint16))
    atomic_write_image(folder / "labels.png", labels.astype(np.uint8))
    atomic_write_json(
        folder / "intrinsics.json",
        {"width": w, "height": h, "intrinsic_matrix": np.asarray(view.intrinsics, np.float64).T.reshape(-1).tolist()},
    )
    truth = {
        "world_to_camera": np.asarray(view.world_to_camera, np.float64).tolist(),
        "metres_per_unit": view.metres_per_unit,
        "depth_scale": view.depth_scale,
        "cloth_verts": None if view.cloth_verts is None else np.asarray(view.cloth_verts, np.float64).tolist(),
        "distractor_box": None if view.distractor_box is None else np.asarray(view.distractor_box).tolist(),
        "labels": LABELS,
    }
    atomic_write_json(folder / "truth.json", truth)
    return folder


# --------------------------------------------------------------------------- helpers
def _positive(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {type(value).__name__}")
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {value}")
    return float(value)


def _finite(values, n: int, name: str) -> np.ndarray:
    try:
        out = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be {n} numbers, got {values!r}") from None
    if out.shape != (n,):
        raise ValueError(f"{name} must be {n} numbers, got shape {out.shape}")
    if not np.isfinite(out).all():
        raise ValueError(f"{name} must be finite, got {out.tolist()}")
    return out


def _sizes(values, n: int, name: str) -> np.ndarray:
    out = _finite(values, n, name)
    if (out <= 0).any():
        raise ValueError(f"{name} must be {n} positive numbers, got {out.tolist()}")
    return out


