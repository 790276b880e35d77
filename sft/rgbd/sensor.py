"""A simulated RGB-D sensor: realistic colour + 16-bit depth of a cloth on a table, with a distractor.

The scene (template units, z up, the table top at z = 0):

- the cloth: the template's faces at ``verts``, double-sided, textured through its UVs;
- a table: one rectangle at ``z = -1e-3`` units (so a cloth lying flat is in front of it), centred
  under the cloth, by default 4 times the cloth's larger extent on each side, with a procedural
  wood grain;
- a distractor: an axis-aligned box standing on the table (0.8 x 0.8 x 1.0 units by default), of
  a saturated red, beside the cloth: outside the cloth's bounding box, inside the camera's view and,
  where the view allows, not in front of the cloth in the image.

Everything is ray cast exactly (Open3D ``RaycastingScene``, one ray per pixel centre with camera-frame
direction ``K^-1 [x, y, 1]^T``, so the hit distance is the z-depth, as in
:mod:`sft.render.raycast`), then scaled to metres by ``metres_per_unit``; the camera's translation
scales likewise and the intrinsics are unchanged. The sensor then degrades the exact z-depth ``z``
(metres), each effect drawn from its own stream of one seed:

1. flying pixels: a pixel whose 4-neighbour lies across a depth jump larger than
   ``10 z / f`` (a surface steeper than about 84 degrees to the ray; ``f`` the mean focal length in
   pixels) takes, with probability ``flying_pixels``, the depth ``z + u (z_n - z)``, ``u ~ U(0, 1)``,
   ``z_n`` the neighbour across the largest jump;
2. noise: ``z += N(0, (noise_at_1m z^2)^2)``, the quadratic growth of structured-light and stereo
   sensors (depth from disparity: ``dz = z^2 / (f b) d(disparity)``);
3. holes where ``|cos|`` of the angle between the surface normal and the viewing ray is below
   ``grazing_cos``, and beyond ``max_range``;
4. quantization: the stored value is ``round(z * depth_scale)`` (uint16, 0 = invalid);
5. blob-shaped dropouts when ``missing > 0``: a white-noise image blurred by a Gaussian of about 2 %
   of the image size, and the ``round(missing * n)`` valid pixels where it is lowest dropped, so the
   holes are blobs and cover that fraction of the ``n`` valid pixels.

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
import warnings
from dataclasses import dataclass, fields
from pathlib import Path

import cv2
import numpy as np
import torch

from sft._open3d import o3d
from sft.camera import Camera
from sft.errors import InputError
from sft.io import atomic_write_image, atomic_write_json
from sft.render.raycast import camera_rays, facing_normals, hit_uvs
from sft.render.shading import DEFAULT_AMBIENT, DEFAULT_LIGHT, lambert
from sft.template import Template
from sft.texture import sample_texture

__all__ = ["LABELS", "SensorModel", "SensorView", "render_sensor_view", "save_sensor_view"]

#: Values of :attr:`SensorView.labels`: what each pixel's ray hits first.
LABELS = {"none": 0, "cloth": 1, "table": 2, "distractor": 3}

_TABLE_DEPTH = 1e-3  # units below z = 0
_TABLE_FACTOR = 4.0  # default table side / the cloth's larger extent
_DISTRACTOR_SIZE = (0.8, 0.8, 1.0)  # units
_DISTRACTOR_RGB = (0.80, 0.16, 0.10)
_BACKGROUND_RGB = (0.18, 0.18, 0.20)
_WOOD_RGB = (0.62, 0.45, 0.28)
_EDGE_JUMP_PX = 10.0  # depth jump, in units of z / f, that makes a depth edge
_BLOB_SIGMA = 0.02  # of the larger image side
_CANDIDATES = 256  # distractor positions tried


@dataclass(frozen=True)
class SensorModel:
    """How the simulated sensor degrades the exact images (see the module docstring for the model).

    Attributes:
        depth_scale: depth PNG value per metre (1000: millimetres), > 0.
        noise_at_1m: depth noise std in metres at 1 m, >= 0; the std grows as ``z^2``.
        grazing_cos: holes where ``|cos|`` of the normal-to-ray angle is below this, in [0, 1).
        flying_pixels: probability that a depth-edge pixel gets a mixed depth, in [0, 1].
        missing: extra fraction of the valid pixels dropped in blobs, in [0, 1).
        max_range: metres, > 0; farther pixels are 0. ``max_range * depth_scale`` must fit 16 bits.
        rgb_noise: colour noise std in 8-bit levels, >= 0.
    """

    depth_scale: float = 1000.0
    noise_at_1m: float = 0.002
    grazing_cos: float = 0.15
    flying_pixels: float = 0.5
    missing: float = 0.0
    max_range: float = 4.0
    rgb_noise: float = 2.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise TypeError(f"SensorModel.{f.name} must be a real number, got {type(value).__name__}")
            if not math.isfinite(value):
                raise ValueError(f"SensorModel.{f.name} must be finite, got {value}")
        checks = (
            ("depth_scale", self.depth_scale > 0, "> 0"),
            ("noise_at_1m", self.noise_at_1m >= 0, ">= 0"),
            ("grazing_cos", 0 <= self.grazing_cos < 1, "in [0, 1)"),
            ("flying_pixels", 0 <= self.flying_pixels <= 1, "in [0, 1]"),
            ("missing", 0 <= self.missing < 1, "in [0, 1)"),
            ("max_range", self.max_range > 0, "> 0"),
            ("rgb_noise", self.rgb_noise >= 0, ">= 0"),
        )
        for name, ok, expected in checks:
            if not ok:
                raise ValueError(f"SensorModel.{name} must be {expected}, got {getattr(self, name)}")
        if self.max_range * self.depth_scale > 65535:
            raise ValueError(
                f"max_range * depth_scale must fit a 16-bit PNG (<= 65535), got "
                f"{self.max_range} m x {self.depth_scale} = {self.max_range * self.depth_scale:g}"
            )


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
        distractor: put the box in the scene.
        distractor_size: (x, y, z) extent of the box in units; default (0.8, 0.8, 1.0).
        distractor_position: (x, y) centre of the box's footprint in units; default drawn from ``seed``
            beside the cloth and inside the view.
        sensor: the :class:`SensorModel`.
        seed: seed of the layout and of every sensor effect; the same seed gives the same bytes.

    Returns:
        :class:`SensorView`, in metres.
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
    mpu = _positive(metres_per_unit, "metres_per_unit")
    lo, hi = verts_np.min(0), verts_np.max(0)
    centre = 0.5 * (lo[:2] + hi[:2])
    if table_size is None:
        side = _TABLE_FACTOR * float(max(hi[0] - lo[0], hi[1] - lo[1], template.shorter_side))
        table_size = (side, side)
    table_size = _sizes(table_size, 2, "table_size")
    box_size = _sizes(_DISTRACTOR_SIZE if distractor_size is None else distractor_size, 3, "distractor_size")
    if distractor_position is not None:
        distractor_position = _finite(distractor_position, 2, "distractor_position")

    seeds = np.random.SeedSequence(int(seed)).spawn(5)
    rng_layout, rng_flying, rng_noise, rng_missing, rng_rgb = (np.random.default_rng(s) for s in seeds)
    k = camera.intrinsics[0].double().numpy()
    w2c = camera.world_to_camera[0].double().numpy()
    h, w = camera.height, camera.width

    # ---------------------------------------------------------------- the scene, in template units
    scene = o3d.t.geometry.RaycastingScene()
    faces = template.faces.cpu().numpy().astype(np.uint32)
    ids = {scene.add_triangles(_o3d(verts_np, np.float32), _o3d(faces, np.uint32)): LABELS["cloth"]}
    if table:
        tv, tf = _rectangle(centre, table_size, -_TABLE_DEPTH)
        ids[scene.add_triangles(_o3d(tv, np.float32), _o3d(tf, np.uint32))] = LABELS["table"]
    box = None
    if distractor:
        z0 = -_TABLE_DEPTH if table else 0.0
        if distractor_position is None:
            distractor_position = _place_distractor(rng_layout, lo, hi, centre, table_size, box_size, z0, k, w2c, w, h)
        box = np.stack([
            [distractor_position[0] - box_size[0] / 2, distractor_position[1] - box_size[1] / 2, z0],
            [distractor_position[0] + box_size[0] / 2, distractor_position[1] + box_size[1] / 2, z0 + box_size[2]],
        ])
        bv, bf = _box(box)
        ids[scene.add_triangles(_o3d(bv, np.float32), _o3d(bf, np.uint32))] = LABELS["distractor"]

    # ---------------------------------------------------------------- exact images
    rays, d_cam, rot = camera_rays(camera, 0)
    eye = -(rot.T @ w2c[:3, 3])
    hit = scene.cast_rays(_o3d(rays, np.float32))
    t = hit["t_hit"].numpy().astype(np.float64)
    hit_any = np.isfinite(t)
    gid = hit["geometry_ids"].numpy().astype(np.int64)
    labels = np.zeros(h * w, np.uint8)
    for geometry, label in ids.items():
        labels[hit_any & (gid == geometry)] = label
    n_cam = facing_normals(hit, d_cam, rot)
    cos = np.abs(np.einsum("ij,ij->i", n_cam, d_cam)) / np.linalg.norm(d_cam, axis=1)

    albedo = np.broadcast_to(np.array(_BACKGROUND_RGB), (h * w, 3)).copy()
    cloth = labels == LABELS["cloth"]
    if cloth.any():
        bary = hit["primitive_uvs"].numpy().astype(np.float64)[cloth]
        tri = faces[hit["primitive_ids"].numpy()[cloth].astype(np.int64)].astype(np.int64)
        uv_hit = hit_uvs(bary, tri, template.uvs.double().numpy())
        albedo[cloth] = sample_texture(template.texture_tensor(), torch.from_numpy(uv_hit).float()[None])[0].double().numpy()
    points = eye + np.where(hit_any, t, 0.0)[:, None] * (d_cam @ rot)  # world hit points, units
    on_table = labels == LABELS["table"]
    albedo[on_table] = _wood(points[on_table, 0], points[on_table, 1], template.shorter_side)
    albedo[labels == LABELS["distractor"]] = _DISTRACTOR_RGB
    shaded = lambert(torch.from_numpy(albedo), torch.from_numpy(n_cam), light=DEFAULT_LIGHT, ambient=DEFAULT_AMBIENT).numpy()
    rgb = np.where(hit_any[:, None], shaded, albedo).reshape(h, w, 3) * 255.0
    if sensor.rgb_noise > 0:
        rgb = rgb + rng_rgb.normal(0.0, sensor.rgb_noise, rgb.shape)
    rgb = np.clip(np.round(rgb), 0, 255).astype(np.uint8)

    # ---------------------------------------------------------------- the sensor's depth
    z = np.where(hit_any, t * mpu, 0.0).reshape(h, w)
    valid = hit_any.reshape(h, w)
    if sensor.flying_pixels > 0:
        z = _flying_pixels(z, valid, 0.5 * (k[0, 0] + k[1, 1]), sensor.flying_pixels, rng_flying)
    if sensor.noise_at_1m > 0:
        z = z + rng_noise.standard_normal(z.shape) * (sensor.noise_at_1m * z**2)
    valid &= (cos.reshape(h, w) >= sensor.grazing_cos) & (z <= sensor.max_range) & (z > 0)
    depth = np.where(valid, np.round(z * sensor.depth_scale), 0.0)
    depth = np.clip(depth, 0, 65535).astype(np.uint16)
    if sensor.missing > 0:
        depth = _drop_blobs(depth, sensor.missing, rng_missing)

    w2c_m = w2c.copy()
    w2c_m[:3, 3] *= mpu
    labels = labels.reshape(h, w)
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
def _o3d(array: np.ndarray, dtype) -> o3d.core.Tensor:
    return o3d.core.Tensor(np.ascontiguousarray(array, dtype=dtype))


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


def _rectangle(centre: np.ndarray, size: np.ndarray, z: float) -> tuple[np.ndarray, np.ndarray]:
    (cx, cy), (sx, sy) = centre, size / 2
    verts = np.array([[cx - sx, cy - sy, z], [cx + sx, cy - sy, z], [cx + sx, cy + sy, z], [cx - sx, cy + sy, z]])
    return verts, np.array([[0, 1, 2], [0, 2, 3]])


def _box(bounds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The 8 corners and 12 outward triangles of the axis-aligned box ``bounds`` (2, 3)."""
    idx = np.array([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)])  # corner i: bit 0 x, bit 1 y, bit 2 z
    verts = bounds[idx, [0, 1, 2]]
    quads = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]
    faces = [tri for a, b, c, d in quads for tri in ((a, b, c), (a, c, d))]
    return verts, np.array(faces)


def _project(points: np.ndarray, k: np.ndarray, w2c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points (..., 3) in the world -> pixels (..., 2) and camera-frame depth (...)."""
    cam = points @ w2c[:3, :3].T + w2c[:3, 3]
    z = cam[..., 2]
    safe = np.where(np.abs(z) < 1e-12, 1e-12, z)
    px = np.stack([k[0, 0] * cam[..., 0] / safe + k[0, 2], k[1, 1] * cam[..., 1] / safe + k[1, 2]], axis=-1)
    return px, z


def _place_distractor(rng, lo, hi, centre, table_size, box_size, z0, k, w2c, w, h) -> np.ndarray:
    """A seeded footprint centre for the box: on the table, clear of the cloth's bounding box by a
    gap, its whole projection in the image and, preferably, not overlapping the cloth's in the image
    (so it never hides the cloth). Candidates are tried in the order drawn; the first that satisfies
    the most conditions wins."""
    half = box_size[:2] / 2
    gap = 0.25 * float(box_size[:2].min())
    reach = float(max(hi[0] - lo[0], hi[1] - lo[1]))
    low = np.maximum(lo[:2] - reach, centre - table_size / 2 + half)
    high = np.maximum(np.minimum(hi[:2] + reach, centre + table_size / 2 - half), low)
    cand = rng.uniform(low, high, size=(_CANDIDATES, 2))
    clear = ((cand + half + gap < lo[:2]) | (cand - half - gap > hi[:2])).any(axis=1)
    # The 8 corners of every candidate box, projected.
    signs = np.array([[sx, sy] for sx in (-1, 1) for sy in (-1, 1)], np.float64)
    foot = cand[:, None, :] + signs[None] * half
    corners = np.concatenate([
        np.concatenate([foot, np.full(foot.shape[:2] + (1,), z0)], axis=-1),
        np.concatenate([foot, np.full(foot.shape[:2] + (1,), z0 + box_size[2])], axis=-1),
    ], axis=1)
    px, z = _project(corners, k, w2c)
    in_view = (z > 0).all(1) & (px[..., 0] >= -0.5).all(1) & (px[..., 0] <= w - 0.5).all(1)
    in_view &= (px[..., 1] >= -0.5).all(1) & (px[..., 1] <= h - 0.5).all(1)
    cloth_corners = np.array([[x, y, zz] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for zz in (lo[2], hi[2])])
    cpx, cz = _project(cloth_corners, k, w2c)
    if (cz > 0).all():
        cmin, cmax = cpx.min(0) - 1.0, cpx.max(0) + 1.0
        apart = (px.max(1) < cmin).any(1) | (px.min(1) > cmax).any(1)
    else:  # the cloth's box straddles the camera plane: cannot tell, so do not prefer
        apart = np.ones(len(cand), bool)
    for ok in (clear & in_view & apart, clear & in_view):
        if ok.any():
            return cand[int(np.argmax(ok))]
    warnings.warn(
        "no position beside the cloth puts the whole distractor in the camera's view; placing it "
        "clear of the cloth anyway (pass distractor_position or distractor=False)",
        stacklevel=3,
    )
    return cand[int(np.argmax(clear))] if clear.any() else cand[0]


def _wood(x: np.ndarray, y: np.ndarray, length: float) -> np.ndarray:
    """A procedural wood grain (N, 3): bands along x, wavy in y; ``length`` sets the scale."""
    s = 4.0 / max(length, 1e-9)
    phase = 1.5 * s * y + 1.5 * np.sin(0.9 * s * x) + 0.6 * np.sin(2.3 * s * x + 1.0)
    grain = 0.5 + 0.5 * np.sin(2.0 * np.pi * phase)
    shade = 0.82 + 0.18 * grain**3
    return np.asarray(_WOOD_RGB)[None] * shade[:, None]


def _flying_pixels(z: np.ndarray, valid: np.ndarray, focal: float, prob: float, rng) -> np.ndarray:
    """Mix depths across depth edges (see the module docstring); ``z`` (H, W) metres."""
    h, w = z.shape
    best = np.zeros_like(z)  # signed jump to the neighbour across the largest edge
    pad_z = np.pad(z, 1)
    pad_v = np.pad(valid, 1)
    for dy, dx in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        zn = pad_z[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w]
        vn = pad_v[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w]
        jump = np.where(valid & vn, zn - z, 0.0)
        edge = np.abs(jump) > _EDGE_JUMP_PX * z / focal
        best = np.where(edge & (np.abs(jump) > np.abs(best)), jump, best)
    edge = best != 0
    draw = rng.random(z.shape)
    mix = rng.random(z.shape)
    chosen = edge & (draw < prob)
    return np.where(chosen, z + mix * best, z)


def _drop_blobs(depth: np.ndarray, fraction: float, rng) -> np.ndarray:
    """Drop ``round(fraction * n)`` of the n valid pixels, where a smooth random field is lowest."""
    valid = depth > 0
    n_drop = round(fraction * int(valid.sum()))
    if n_drop == 0:
        return depth
    sigma = max(1.0, _BLOB_SIGMA * max(depth.shape))
    field = cv2.GaussianBlur(rng.standard_normal(depth.shape).astype(np.float32), (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
    idx = np.flatnonzero(valid)
    drop = idx[np.argsort(field.ravel()[idx], kind="stable")[:n_drop]]
    out = depth.copy()
    out.reshape(-1)[drop] = 0
    return out
