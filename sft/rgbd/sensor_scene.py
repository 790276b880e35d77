"""The scene that the simulated RGB-D sensor (:mod:`sft.rgbd.sensor`) ray casts, in template units,
z up, the table top at z = 0:

- the cloth: the template's faces at ``verts``, double-sided, textured through its UVs;
- a table: one rectangle at ``z = -1e-3`` units (so a cloth lying flat is in front of it), centred
  under the cloth, by default 4 times the cloth's larger extent on each side, with a procedural
  wood grain (:func:`wood`);
- a distractor: an axis-aligned box standing on the table (0.8 x 0.8 x 1.0 units by default), of
  a saturated red, beside the cloth: outside the cloth's bounding box, inside the camera's view and,
  where the view allows, not in front of the cloth in the image (:func:`place_distractor`).
"""

from __future__ import annotations

import warnings

import numpy as np

from sft._open3d import o3d

__all__ = ["LABELS", "TABLE_DEPTH", "TABLE_FACTOR", "DISTRACTOR_SIZE", "DISTRACTOR_RGB", "raycasting_scene", "rectangle",
           "box_bounds", "box_mesh", "project", "place_distractor", "wood"]

#: What each pixel's ray hits first (:attr:`sft.rgbd.sensor.SensorView.labels`).
LABELS = {"none": 0, "cloth": 1, "table": 2, "distractor": 3}

TABLE_DEPTH = 1e-3  # units below z = 0
TABLE_FACTOR = 4.0  # default table side / the cloth's larger extent
DISTRACTOR_SIZE = (0.8, 0.8, 1.0)  # units
DISTRACTOR_RGB = (0.80, 0.16, 0.10)
_WOOD_RGB = (0.62, 0.45, 0.28)
_CANDIDATES = 256  # distractor positions tried


def raycasting_scene(verts: np.ndarray, faces: np.ndarray, *, table: tuple[np.ndarray, np.ndarray] | None = None,
                     box: np.ndarray | None = None) -> tuple[o3d.t.geometry.RaycastingScene, dict[int, int]]:
    """The Open3D ``RaycastingScene`` of the cloth (``verts`` (V, 3), ``faces`` (F, 3)), the table
    (``table``: its (2,) centre and (2,) size; a :func:`rectangle` at ``z = -TABLE_DEPTH``) and the
    box (``box``: its (2, 3) min and max corners, :func:`box_mesh`), all in template units; returns
    it with ``{geometry id: LABELS value}``."""
    scene = o3d.t.geometry.RaycastingScene()
    ids = {scene.add_triangles(_o3d(verts, np.float32), _o3d(faces.astype(np.uint32), np.uint32)): LABELS["cloth"]}
    if table is not None:
        tv, tf = rectangle(table[0], table[1], -TABLE_DEPTH)
        ids[scene.add_triangles(_o3d(tv, np.float32), _o3d(tf, np.uint32))] = LABELS["table"]
    if box is not None:
        bv, bf = box_mesh(box)
        ids[scene.add_triangles(_o3d(bv, np.float32), _o3d(bf, np.uint32))] = LABELS["distractor"]
    return scene, ids


def rectangle(centre: np.ndarray, size: np.ndarray, z: float) -> tuple[np.ndarray, np.ndarray]:
    """The 4 corners (4, 3) and 2 triangles (2, 3), facing +z, of the axis-aligned rectangle of
    ``size`` (2,) centred at ``centre`` (2,) in the plane at height ``z``."""
    (cx, cy), (sx, sy) = centre, size / 2
    verts = np.array([[cx - sx, cy - sy, z], [cx + sx, cy - sy, z], [cx + sx, cy + sy, z], [cx - sx, cy + sy, z]])
    return verts, np.array([[0, 1, 2], [0, 2, 3]])


def box_bounds(position: np.ndarray, size: np.ndarray, z0: float) -> np.ndarray:
    """(2, 3) min and max corners of the box of ``size`` (3,) standing at ``z0`` on the footprint
    centred at ``position`` (2,)."""
    return np.stack([
        [position[0] - size[0] / 2, position[1] - size[1] / 2, z0],
        [position[0] + size[0] / 2, position[1] + size[1] / 2, z0 + size[2]],
    ])


def box_mesh(bounds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The 8 corners and 12 outward triangles of the axis-aligned box ``bounds`` (2, 3)."""
    idx = np.array([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)])  # corner i: bit 0 x, bit 1 y, bit 2 z
    verts = bounds[idx, [0, 1, 2]]
    quads = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]
    faces = [tri for a, b, c, d in quads for tri in ((a, b, c), (a, c, d))]
    return verts, np.array(faces)


def project(points: np.ndarray, k: np.ndarray, w2c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points (..., 3) in the world -> pixels (..., 2) and camera-frame depth (...)."""
    cam = points @ w2c[:3, :3].T + w2c[:3, 3]
    z = cam[..., 2]
    safe = np.where(np.abs(z) < 1e-12, 1e-12, z)
    px = np.stack([k[0, 0] * cam[..., 0] / safe + k[0, 2], k[1, 1] * cam[..., 1] / safe + k[1, 2]], axis=-1)
    return px, z


def place_distractor(rng, lo, hi, centre, table_size, box_size, z0, k, w2c, w, h) -> np.ndarray:
    """A seeded (2,) footprint centre for the box: on the table, clear of the cloth's bounding box
    by a gap of a quarter of the box's smaller side, its whole projection in the image and,
    preferably, not overlapping the cloth's in the image (so it never hides the cloth). 256
    candidates are drawn from ``rng``; the first that satisfies the most conditions wins.

    Args:
        lo, hi: (3,) corners of the cloth's bounding box. centre: (2,) the table's centre.
        table_size: (2,) and box_size: (3,) extents. z0: height of the box's bottom.
        k: (3, 3) intrinsics, w2c: (4, 4) world-to-camera, w, h: image size of the camera.

    Warns:
        UserWarning: no candidate puts the whole box in the view (it is placed clear of the cloth
            anyway).
    """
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
    px, z = project(corners, k, w2c)
    in_view = (z > 0).all(1) & (px[..., 0] >= -0.5).all(1) & (px[..., 0] <= w - 0.5).all(1)
    in_view &= (px[..., 1] >= -0.5).all(1) & (px[..., 1] <= h - 0.5).all(1)
    cloth_corners = np.array([[x, y, zz] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for zz in (lo[2], hi[2])])
    cpx, cz = project(cloth_corners, k, w2c)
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


def wood(x: np.ndarray, y: np.ndarray, length: float) -> np.ndarray:
    """A procedural wood grain (N, 3): bands along x, wavy in y; ``length`` sets the scale."""
    s = 4.0 / max(length, 1e-9)
    phase = 1.5 * s * y + 1.5 * np.sin(0.9 * s * x) + 0.6 * np.sin(2.3 * s * x + 1.0)
    grain = 0.5 + 0.5 * np.sin(2.0 * np.pi * phase)
    shade = 0.82 + 0.18 * grain**3
    return np.asarray(_WOOD_RGB)[None] * shade[:, None]


def _o3d(array: np.ndarray, dtype) -> o3d.core.Tensor:
    return o3d.core.Tensor(np.ascontiguousarray(array, dtype=dtype))
