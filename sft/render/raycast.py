"""Exact rendering by ray casting (Open3D ``RaycastingScene``): the ground truth of every image.

One ray per pixel centre. Rays are built here rather than with Open3D's ``create_rays_pinhole``,
which puts pixel centres half a pixel off the OpenCV convention: the ray of pixel (x, y) has
camera-frame direction ``K^-1 [x, y, 1]^T``, whose z component is 1, so the hit distance ``t_hit`` is
the z-depth itself.

Outputs per pixel: RGB (texture at the hit's UV, shaded by :func:`sft.render.shading.lambert`),
z-depth, the face's geometric normal in the camera frame turned to face the camera (the cloth is
double-sided), a mask and the id of the face hit (-1 for none).
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np
import torch

from sft._open3d import o3d
from sft.camera import Camera
from sft.render.shading import DEFAULT_AMBIENT, DEFAULT_LIGHT, lambert
from sft.texture import sample_texture

__all__ = ["RenderOutput", "Hits", "raycast", "raycast_hits", "grey_image", "render_template", "camera_rays", "facing_normals", "hit_uvs",
           "template_texture"]


@dataclass(frozen=True)
class RenderOutput:
    """Images of a batch of B renders, channels first.

    Attributes:
        rgb: (B, 3, H, W) float in [0, 1]; 0 where nothing is hit.
        depth: (B, 1, H, W) z-depth; 0 where nothing is hit.
        normals: (B, 3, H, W) unit camera-frame normals facing the camera; 0 where nothing is hit.
        mask: (B, 1, H, W) bool, True where the mesh is hit.
        face_ids: (B, 1, H, W) int64 face index, -1 where nothing is hit.
        bary: (B, 3, H, W) barycentric coordinates of the hit point in that face (weights of its
            three corners, in the order of ``faces``); 0 where nothing is hit.
    """

    rgb: torch.Tensor
    depth: torch.Tensor
    normals: torch.Tensor
    mask: torch.Tensor
    face_ids: torch.Tensor
    bary: torch.Tensor

    def __getitem__(self, index: int) -> RenderOutput:
        sl = slice(index, index + 1 if index != -1 else None)
        return RenderOutput(self.rgb[sl], self.depth[sl], self.normals[sl], self.mask[sl], self.face_ids[sl], self.bary[sl])


def camera_rays(camera: Camera, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rays of camera ``index``: (H*W, 6) float32 world origin+direction, the (H*W, 3) camera-frame
    directions and the (3, 3) world-to-camera rotation (float64). Built once per camera (by its
    values: a tracked sequence's frames each bring their own copy of one camera) and shared: the
    arrays are read-only."""
    k = camera.intrinsics[index].detach().cpu().double()
    w2c = camera.world_to_camera[index].detach().cpu().double()
    key = (k.numpy().tobytes(), w2c.numpy().tobytes(), camera.width, camera.height)
    found = _RAYS.get(key)
    if found is None:
        if len(_RAYS) >= _RAYS_KEPT:
            _RAYS.pop(next(iter(_RAYS)))  # the oldest
        found = _RAYS[key] = _camera_rays(camera, k, w2c)
    return found


_RAYS: dict = {}
_RAYS_KEPT = 4  # cameras kept (a 640 x 480 camera's rays take 14 MB)


def _camera_rays(camera: Camera, k: torch.Tensor, w2c: torch.Tensor) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`camera_rays` of the camera with intrinsics ``k`` (3, 3) and pose ``w2c`` (4, 4), computed."""
    grid = camera.pixel_grid(dtype=torch.float64).reshape(-1, 2)
    d_cam = torch.stack(
        [(grid[:, 0] - k[0, 2]) / k[0, 0], (grid[:, 1] - k[1, 2]) / k[1, 1], torch.ones(len(grid), dtype=torch.float64)],
        dim=-1,
    )
    rot = w2c[:3, :3]
    centre = -(rot.T @ w2c[:3, 3])
    d_world = d_cam @ rot  # rows: R^T d
    rays = torch.cat([centre.expand_as(d_world), d_world], dim=-1)
    out = (rays.float().numpy(), d_cam.numpy(), rot.numpy().copy())
    for a in out:
        a.setflags(write=False)
    return out


def facing_normals(hit: dict, d_cam: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """(N, 3) camera-frame geometric normals of the faces ``hit`` (a ``cast_rays`` answer), turned
    towards the camera (the cloth is double-sided); 0 where the ray hit nothing."""
    mask = np.isfinite(hit["t_hit"].numpy())
    out = np.zeros((len(mask), 3))
    n_cam = hit["primitive_normals"].numpy()[mask].astype(np.float64) @ rot.T  # the hits only
    flip = np.sign(np.einsum("ij,ij->i", n_cam, d_cam[mask]))
    out[mask] = -np.where(flip == 0, 1.0, flip)[:, None] * n_cam
    return out


def hit_uvs(bary: np.ndarray, tri: np.ndarray, uvs: np.ndarray) -> np.ndarray:
    """(N, 2) UVs at hits with barycentrics ``bary`` (N, 2) = (a, b) on triangles ``tri`` (N, 3):
    p = (1 - a - b) p0 + a p1 + b p2, and likewise for UV."""
    return (1.0 - bary[:, :1] - bary[:, 1:2]) * uvs[tri[:, 0]] + bary[:, :1] * uvs[tri[:, 1]] + bary[:, 1:2] * uvs[tri[:, 2]]


@dataclass(frozen=True)
class Hits:
    """What each pixel's ray hits, as NumPy arrays (the geometry alone: no colour, no normals).

    Attributes:
        face_ids: (H, W) int64 face index, -1 where nothing is hit.
        bary: (H, W, 3) float64 barycentric coordinates of the hit in that face; 0 where nothing is hit.
        depth: (H, W) float64 z-depth; 0 where nothing is hit.
    """

    face_ids: np.ndarray
    bary: np.ndarray
    depth: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        """(H, W) bool, True where the mesh is hit."""
        return self.face_ids >= 0


def _cast(verts: np.ndarray, faces: np.ndarray, rays: np.ndarray) -> tuple[dict, np.ndarray]:
    """Open3D's answer for the rays (N, 6) against one mesh (``verts`` (V, 3) float32, ``faces``
    (F, 3) uint32), and the (N,) hit mask."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(verts)), o3d.core.Tensor(faces))
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    return hit, np.isfinite(hit["t_hit"].numpy())


def _hit_arrays(hit: dict, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per ray: the (N,) int64 face id (-1 where none), the (N, 3) float64 barycentrics (0 where
    none: Open3D's primitive_uvs (u, v) weigh the face's corners 1 and 2; corner 0 gets 1 - u - v)
    and the (N,) float64 z-depth (0 where none)."""
    fid = np.where(mask, hit["primitive_ids"].numpy().astype(np.int64), -1)
    uv_prim = hit["primitive_uvs"].numpy().astype(np.float64)
    bary = np.where(mask[:, None], np.concatenate([1.0 - uv_prim.sum(1, keepdims=True), uv_prim], 1), 0.0)
    return fid, bary, np.where(mask, hit["t_hit"].numpy().astype(np.float64), 0.0)


def raycast_hits(verts: np.ndarray | torch.Tensor, faces: np.ndarray | torch.Tensor, camera: Camera) -> Hits:
    """The faces, barycentrics and depths one mesh shows a camera, without the images of
    :func:`raycast` (for callers that need only where each pixel lands on the surface, many times
    a frame).

    Args:
        verts: (V, 3) world positions.
        faces: (F, 3) triangles.
        camera: one camera (its first, when a batch).

    Only the rays of the pixels around the vertices' image (:func:`_covered_pixels`) are cast;
    the others miss.

    Returns:
        :class:`Hits` of the camera's image size.
    """
    v = np.asarray(verts.detach().cpu() if isinstance(verts, torch.Tensor) else verts, dtype=np.float32)
    f = np.asarray(faces.detach().cpu() if isinstance(faces, torch.Tensor) else faces).astype(np.uint32)
    if v.ndim != 2 or v.shape[1] != 3 or not np.isfinite(v).all():
        raise ValueError(f"verts must be finite, of shape (V, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or (f.size and int(f.max()) >= len(v)):
        raise ValueError(f"faces must have shape (F, 3) and index the {len(v)} vertices")
    rays, _, _ = camera_rays(camera, 0)
    h, w = camera.height, camera.width
    pixels = _covered_pixels(v, camera)
    if pixels is None:  # a vertex at or behind the camera's plane: every ray is cast
        fid, bary, depth = _hit_arrays(*_cast(v, f, rays))
        return Hits(fid.reshape(h, w), bary.reshape(h, w, 3), depth.reshape(h, w))
    fid, bary, depth = np.full(h * w, -1, np.int64), np.zeros((h * w, 3)), np.zeros(h * w)
    if len(pixels):
        fid[pixels], bary[pixels], depth[pixels] = _hit_arrays(*_cast(v, f, rays[pixels]))
    return Hits(fid.reshape(h, w), bary.reshape(h, w, 3), depth.reshape(h, w))


def _covered_pixels(verts: np.ndarray, camera: Camera) -> np.ndarray | None:
    """(N,) the flat indices of the pixels in the bounding box, a pixel wider each side, of the
    projected vertices (V, 3): no other pixel's ray can hit the mesh, since a triangle wholly in
    front of the camera projects inside its corners' hull. None when a vertex lies less than
    1e-6 in front of the camera (then a triangle's image is not bounded by its corners')."""
    k = camera.intrinsics[0].detach().cpu().double().numpy()
    w2c = camera.world_to_camera[0].detach().cpu().double().numpy()
    p = verts.astype(np.float64) @ w2c[:3, :3].T + w2c[:3, 3]
    if len(p) == 0 or p[:, 2].min() <= 1e-6:
        return None
    u = k[0, 0] * p[:, 0] / p[:, 2] + k[0, 2]  # as the rays are made (camera_rays: no skew)
    v = k[1, 1] * p[:, 1] / p[:, 2] + k[1, 2]
    x0, x1 = max(int(np.floor(u.min())) - 1, 0), min(int(np.ceil(u.max())) + 2, camera.width)
    y0, y1 = max(int(np.floor(v.min())) - 1, 0), min(int(np.ceil(v.max())) + 2, camera.height)
    if x0 >= x1 or y0 >= y1:
        return np.zeros(0, np.int64)
    return (np.arange(y0, y1)[:, None] * camera.width + np.arange(x0, x1)[None, :]).ravel()


def raycast(
    verts: torch.Tensor,
    faces: torch.Tensor,
    camera: Camera,
    *,
    uvs: torch.Tensor | None = None,
    texture: torch.Tensor | None = None,
    light: tuple[float, float, float] = DEFAULT_LIGHT,
    ambient: float = DEFAULT_AMBIENT,
    shade: bool = True,
) -> RenderOutput:
    """Render meshes exactly.

    Args:
        verts: (B, V, 3) or (V, 3) world positions.
        faces: (F, 3) int64 triangles.
        camera: B cameras, or one camera used for every mesh (or B cameras for one mesh).
        uvs: (V, 2) texture coordinates; with ``texture``, RGB is the shaded texture.
        texture: (3, Ht, Wt) float texture in [0, 1]; without it, the albedo is a uniform 0.8 grey.
        light: direction towards the light in the camera frame.
        ambient: ambient fraction of the shading, in [0, 1].
        shade: False: ``rgb`` is left 0 (no texture lookup, no shading), for callers that need
            only the geometry (mask, depth, normals, face ids, barycentrics), which is the same.

    Returns:
        :class:`RenderOutput` with float32 images on the device of ``verts``.
    """
    if not isinstance(verts, torch.Tensor):
        raise TypeError(f"verts must be a torch.Tensor, got {type(verts).__name__}")
    if verts.ndim == 2:
        verts = verts[None]
    if verts.ndim != 3 or verts.shape[-1] != 3:
        raise ValueError(f"verts must have shape (B, V, 3) or (V, 3), got {tuple(verts.shape)}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {tuple(faces.shape)}")
    if faces.numel() and (int(faces.min()) < 0 or int(faces.max()) >= verts.shape[1]):
        raise ValueError(f"faces index vertices outside [0, {verts.shape[1]})")
    if not torch.isfinite(verts).all():
        raise ValueError("verts must be finite")
    if (uvs is None) != (texture is None):
        raise ValueError("uvs and texture must be given together")
    if uvs is not None and uvs.shape != (verts.shape[1], 2):
        raise ValueError(f"uvs must have shape ({verts.shape[1]}, 2), got {tuple(uvs.shape)}")
    if texture is not None and (texture.ndim != 3 or texture.shape[0] != 3):
        raise ValueError(f"texture must have shape (3, Ht, Wt), got {tuple(texture.shape)}")
    batch = max(len(verts), len(camera))
    if len(verts) not in (1, batch) or len(camera) not in (1, batch):
        raise ValueError(f"cannot pair {len(verts)} meshes with {len(camera)} cameras")

    h, w = camera.height, camera.width
    faces_np = faces.detach().cpu().numpy().astype(np.uint32)
    out = {name: [] for name in ("rgb", "depth", "normals", "mask", "face_ids", "bary")}
    for b in range(batch):
        vb = verts[b if len(verts) > 1 else 0].detach().cpu().float().numpy()
        rays, d_cam, rot = camera_rays(camera, b if len(camera) > 1 else 0)
        hit, mask = _cast(vb, faces_np, rays)
        fid, bary, depth = _hit_arrays(hit, mask)
        n_cam = facing_normals(hit, d_cam, rot)

        normals_t = torch.from_numpy(n_cam).float()
        rgb = torch.zeros(h * w, 3)
        if shade and mask.any():  # the pixels that hit the mesh; the others stay 0
            on = np.nonzero(mask)[0]
            if texture is not None:
                uv_hit = hit_uvs(bary[on, 1:], faces_np[fid[on]].astype(np.int64), uvs.detach().cpu().double().numpy())
                albedo = sample_texture(texture.detach().cpu().float(), torch.from_numpy(uv_hit).float()[None])[0]
            else:
                albedo = torch.full((len(on), 3), 0.8)
            rgb[torch.from_numpy(on)] = lambert(albedo, normals_t[torch.from_numpy(on)], light=light, ambient=ambient)

        out["rgb"].append(rgb.T.reshape(3, h, w))
        out["depth"].append(torch.from_numpy(depth).float().reshape(1, h, w))
        out["normals"].append(normals_t.T.reshape(3, h, w))
        out["mask"].append(torch.from_numpy(mask).reshape(1, h, w))
        out["face_ids"].append(torch.from_numpy(fid).reshape(1, h, w))
        out["bary"].append(torch.from_numpy(bary.T.copy()).float().reshape(3, h, w))
    device = verts.device
    return RenderOutput(**{k: torch.stack(v).to(device) for k, v in out.items()})


def render_template(template, camera: Camera, verts: torch.Tensor | None = None, **options) -> RenderOutput:
    """Render a :class:`~sft.Template` (its rest shape, or ``verts`` (B, V, 3) / (V, 3)) with its texture."""
    return raycast(
        template.verts if verts is None else verts,
        template.faces,
        camera,
        uvs=template.uvs,
        texture=template_texture(template),
        **options,
    )


# Each template's texture as floats, by template object (a Template is frozen), device and dtype.
_TEXTURES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def template_texture(template, *, device: torch.device | str | None = None, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(3, Ht, Wt) ``template.texture_tensor(device=device, dtype=dtype)``, converted once per template
    object, device and dtype and then shared by every render of that template (a tracked sequence
    renders one template several times a frame): treat it as read-only."""
    key = (str(torch.device("cpu") if device is None else torch.device(device)), dtype)
    cached = _TEXTURES.setdefault(template, {})
    if key not in cached:
        cached[key] = template.texture_tensor(device=device, dtype=dtype)
    return cached[key]


# Each template's texture as one 8-bit grey image (Ht, Wt), by template object.
_GREY_TEXTURES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def grey_image(template, camera: Camera, verts: np.ndarray | torch.Tensor, hits: Hits, *,
               light: tuple[float, float, float] = DEFAULT_LIGHT, ambient: float = DEFAULT_AMBIENT) -> np.ndarray:
    """(H, W) uint8 luminance of the shaded, textured render of ``verts`` (V, 3) whose ray hits are
    ``hits`` (:func:`raycast_hits` of the same vertices and camera), computed in NumPy and OpenCV
    from the hits: the grey texture (Rec. 601 luminance of the 8-bit texture) sampled bilinearly
    at each hit's UV, times the Lambert factor of :func:`sft.render.shading.lambert`. It matches
    the grey of :func:`render_template`'s image to within a few levels (the texture is quantised
    before it is sampled, not after), for callers that compare it with a photograph many times a
    frame (optical flow), where the render's full RGB is not needed.
    """
    import cv2

    from sft.texture import rgb_to_uint8

    grey_texture = _GREY_TEXTURES.get(template)
    if grey_texture is None:
        grey_texture = cv2.cvtColor(rgb_to_uint8(template_texture(template)), cv2.COLOR_RGB2GRAY).astype(np.float32)
        _GREY_TEXTURES[template] = grey_texture
    v = np.asarray(verts.detach().cpu() if isinstance(verts, torch.Tensor) else verts, dtype=np.float64)
    faces = template.faces.cpu().numpy()
    out = np.zeros(hits.face_ids.shape, np.uint8)
    ys, xs = np.nonzero(hits.mask)
    if not len(ys):
        return out
    fid = hits.face_ids[ys, xs]
    tri = faces[fid]
    uv = hit_uvs(hits.bary[ys, xs, 1:], tri, template.uvs.cpu().double().numpy())
    th, tw = grey_texture.shape
    # grid_sample's align_corners=False: u = 0 and 1 are the outer edges of the border texels; v points up
    map_x = (uv[:, 0] * tw - 0.5).astype(np.float32)[:, None]
    map_y = ((1.0 - uv[:, 1]) * th - 0.5).astype(np.float32)[:, None]
    albedo = cv2.remap(grey_texture, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)[:, 0]
    a, b, c = v[tri[:, 0]], v[tri[:, 1]], v[tri[:, 2]]
    normal = np.cross(b - a, c - a)
    _, _, rot = camera_rays(camera, 0)  # the world-to-camera rotation, kept with the camera's rays
    normal = normal @ rot.T
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-30)
    l = np.asarray(light, np.float64)
    cos = np.abs(normal @ (l / np.linalg.norm(l)))
    out[ys, xs] = np.clip(np.rint(albedo * (ambient + (1.0 - ambient) * cos)), 0, 255).astype(np.uint8)
    return out
