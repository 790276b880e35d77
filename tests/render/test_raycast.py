from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from matplotlib.path import Path as PolygonPath

import sft
from sft.render import raycast, render_template


def _plane_mesh(center, normal, size=3.0, n=4):
    """A square (2 n^2 triangles) of side `size` centred at `center`, perpendicular to `normal`."""
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    a = np.cross(normal, [0.3, 0.5, 0.8]); a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    s = np.linspace(-size / 2, size / 2, n + 1)
    uu, vv = np.meshgrid(s, s)
    verts = np.asarray(center) + uu.reshape(-1, 1) * a + vv.reshape(-1, 1) * b
    t = sft.Template.grid(1.0, 1.0, n + 1, n + 1, texture="plain", texture_px_per_unit=8)
    return torch.from_numpy(verts).float(), t.faces, (a, b)


def _cylinder_mesh(radius, length, segments=256, rows=4):
    """A cylinder along world y through the origin, radius `radius` (open, double-sided)."""
    phi = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    y = np.linspace(-length / 2, length / 2, rows + 1)
    verts = np.stack(np.broadcast_arrays(radius * np.cos(phi)[None], y[:, None], radius * np.sin(phi)[None]), -1).reshape(-1, 3)
    faces = []
    for j in range(rows):
        for i in range(segments):
            a, b = j * segments + i, j * segments + (i + 1) % segments
            c, d = a + segments, b + segments
            faces += [[a, b, d], [a, d, c]]
    return torch.from_numpy(verts).float(), torch.tensor(faces, dtype=torch.int64)


def _rays_world(camera):
    k = camera.intrinsics[0].double()
    grid = camera.pixel_grid(dtype=torch.float64)
    d = torch.stack([(grid[..., 0] - k[0, 2]) / k[0, 0], (grid[..., 1] - k[1, 2]) / k[1, 1], torch.ones(grid.shape[:2], dtype=torch.float64)], -1)
    rot = camera.world_to_camera[0, :3, :3].double()
    return camera.center[0].double(), d @ rot, d  # origin, world directions (camera z = 1), camera directions


class TestAnalytic:
    def test_tilted_plane_depth_and_normals(self):
        cam = sft.Camera.look_at(eye=(0.0, -2.0, 6.0), target=(0.0, 0.0, 0.0), width=96, height=72, fov_deg=40.0)
        normal = np.array([0.3, -0.2, 1.0]); normal /= np.linalg.norm(normal)
        verts, faces, _ = _plane_mesh([0.1, 0.2, 0.3], normal, size=4.0)
        out = raycast(verts, faces, cam)
        origin, d_world, d_cam = _rays_world(cam)
        n = torch.from_numpy(normal)
        t = (n @ (torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64) - origin)) / (d_world @ n)
        mask = out.mask[0, 0]
        assert mask.float().mean() > 0.3
        depth = out.depth[0, 0].double()
        rel = ((depth - t).abs() / t)[mask]
        assert float(rel.max()) < 1e-3 and float(rel.mean()) < 1e-5
        assert (depth[~mask] == 0).all()
        # camera-frame normal facing the camera, the same at every pixel
        n_cam = cam.world_to_camera[0, :3, :3].double() @ n
        n_cam = n_cam if float(n_cam[2]) < 0 else -n_cam
        got = out.normals[0].double().permute(1, 2, 0)[mask]
        assert float((got - n_cam).abs().max()) < 1e-5

    def test_cylinder_depth_and_normals(self):
        radius = 1.0
        cam = sft.Camera.look_at(eye=(0.0, -1.0, 5.0), target=(0.0, 0.0, 0.0), width=64, height=64, fov_deg=45.0)
        verts, faces = _cylinder_mesh(radius, 6.0)
        out = raycast(verts, faces, cam)
        origin, d_world, _ = _rays_world(cam)
        # Ray-cylinder (x^2 + z^2 = r^2): solve |o_xz + t d_xz|^2 = r^2 for the nearer root.
        o, d = origin[[0, 2]], d_world[..., [0, 2]]
        a = (d * d).sum(-1)
        b = 2 * (d * o).sum(-1)
        c = (o * o).sum() - radius**2
        disc = b * b - 4 * a * c
        t = (-b - disc.clamp(min=0).sqrt()) / (2 * a)
        hit_y = origin[1] + t * d_world[..., 1]
        expected = (disc > 0) & (hit_y.abs() < 3.0)
        mask = out.mask[0, 0]
        # every pixel well inside the silhouette is hit, and the depth is the analytic one
        inner = expected & (disc > 0.05 * disc.max())
        assert bool(mask[inner].all())
        rel = ((out.depth[0, 0].double() - t).abs() / t)[inner]
        assert float(rel.max()) < 1e-3
        point = origin + t[..., None] * d_world
        n_world = torch.stack([point[..., 0], torch.zeros_like(t), point[..., 2]], -1) / radius
        n_cam = n_world @ cam.world_to_camera[0, :3, :3].double().T
        cos = (out.normals[0].double().permute(1, 2, 0) * n_cam).sum(-1)[inner]
        assert float(torch.rad2deg(torch.acos(cos.clamp(-1, 1))).max()) < 1.0  # faceted: within half a facet

    def test_mask_area(self):
        cam = sft.Camera.look_at(eye=(0.0, 0.0, 5.0), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), width=96, height=96, fov_deg=50.0)
        verts, faces, _ = _plane_mesh([0.2, -0.1, 0.0], [0.4, 0.1, 1.0], size=2.5)
        out = raycast(verts, faces, cam)
        corners = verts.reshape(5, 5, 3)[[0, 0, -1, -1], [0, -1, -1, 0]]
        poly = cam.project(corners[None].double())[0].numpy()
        x, y = poly[:, 0], poly[:, 1]
        area = 0.5 * abs(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1)))
        count = int(out.mask.sum())
        assert count == pytest.approx(area, rel=0.02)
        # and exactly the pixel centres inside the projected polygon (up to boundary ties)
        centres = cam.pixel_grid().reshape(-1, 2).numpy()
        inside = PolygonPath(poly).contains_points(centres).reshape(96, 96)
        assert int((inside != out.mask[0, 0].numpy()).sum()) <= 2


class TestTexture:
    def test_top_view_shows_texture_upright(self):
        # A 2 x 2 cloth seen from above with image up = +y: the image must be the texture itself.
        tex = np.zeros((64, 64, 3), np.uint8)
        tex[:32, :32] = (255, 0, 0)  # top-left red
        tex[:32, 32:] = (0, 255, 0)  # top-right green
        tex[32:, :32] = (0, 0, 255)
        tex[32:, 32:] = (255, 255, 255)
        t = sft.Template.grid(2.0, 2.0, 3, 3, texture=tex)
        f = 32.0 / math.tan(math.radians(20.0))
        cam = sft.Camera.from_params(fx=f, fy=f, cx=31.5, cy=31.5, width=64, height=64,
                                     world_to_camera=sft.Camera.look_at(eye=(0, 0, 5.0), up=(0, 1, 0)).world_to_camera[0])
        out = render_template(t, cam, light=(0.0, 0.0, -1.0), ambient=0.0)  # light along the normal: no shading
        rgb = out.rgb[0].permute(1, 2, 0)
        px = lambda x, y: rgb[y, x].tolist()  # noqa: E731
        # the cloth spans about +-0.2 * 64 / tan(20deg) ... sample well inside each quadrant
        assert px(26, 26) == pytest.approx([1, 0, 0], abs=1e-3)
        assert px(37, 26) == pytest.approx([0, 1, 0], abs=1e-3)
        assert px(26, 37) == pytest.approx([0, 0, 1], abs=1e-3)
        assert px(37, 37) == pytest.approx([1, 1, 1], abs=1e-3)

    def test_shading_double_sided(self, small_template, top_camera):
        front = render_template(small_template, top_camera)
        flipped = sft.Template(small_template.verts, small_template.faces[:, [0, 2, 1]], small_template.uvs, small_template.texture)
        back = render_template(flipped, top_camera)
        assert torch.allclose(front.rgb, back.rgb) and torch.allclose(front.normals, back.normals)
        assert (front.normals[0, 2][front.mask[0, 0]] < 0).all()  # faces the camera (camera looks along +z)


class TestBatch:
    def test_cardinality_and_face_ids(self, small_template, top_camera, oblique_camera):
        v = torch.stack([small_template.verts, small_template.verts + torch.tensor([0.3, 0.0, 0.5])])
        out = render_template(small_template, top_camera, v)
        assert out.rgb.shape == (2, 3, 64, 64) and out.depth.shape == (2, 1, 64, 64) and out.face_ids.dtype == torch.int64
        single = render_template(small_template, top_camera, v[1])
        assert torch.equal(out.depth[1:], single.depth) and torch.equal(out.rgb[1:], single.rgb)
        ids = out.face_ids[0, 0]
        assert ((ids >= 0) == out.mask[0, 0]).all() and int(ids.max()) < small_template.num_faces
        # depth of the lifted copy is 0.5 less everywhere it is hit by both
        both = out.mask[0, 0] & out.mask[1, 0]
        assert torch.allclose((out.depth[0, 0] - out.depth[1, 0])[both], torch.tensor(0.5), atol=1e-4)

    def test_barycentrics_rebuild_the_hit_points(self, small_template, oblique_camera):
        v = small_template.verts.clone()
        v[:, 2] = 0.2 * torch.sin(1.5 * v[:, 0])  # not flat, so a wrong corner order would show
        out = render_template(small_template, oblique_camera, v)
        ys, xs = torch.nonzero(out.mask[0, 0], as_tuple=True)
        bary = out.bary[0][:, ys, xs].T.double()
        assert (bary >= -1e-6).all() and torch.allclose(bary.sum(1), torch.ones(len(ys), dtype=torch.float64), atol=1e-5)
        corners = v.double()[small_template.faces[out.face_ids[0, 0, ys, xs]]]
        rebuilt = torch.einsum("nk,nkc->nc", bary, corners)
        pixels = torch.stack([xs, ys], 1).double()[None]
        seen = oblique_camera.to(dtype=torch.float64).unproject(pixels, out.depth[0, 0, ys, xs].double()[None])[0]
        assert (rebuilt - seen).norm(dim=1).max() < 1e-4
        assert (out.bary[0][:, ~out.mask[0, 0]] == 0).all()
        assert out[0].bary.shape == out.bary.shape

    def test_unshaded_render_has_the_same_geometry(self, small_template, oblique_camera):
        v = small_template.verts.clone()
        v[:, 2] = 0.2 * torch.sin(1.5 * v[:, 0])
        shaded = render_template(small_template, oblique_camera, v)
        bare = render_template(small_template, oblique_camera, v, shade=False)
        for name in ("depth", "normals", "mask", "face_ids", "bary"):
            assert torch.equal(getattr(bare, name), getattr(shaded, name)), name
        assert shaded.rgb.abs().sum() > 0 and (bare.rgb == 0).all()

    def test_exception(self, small_template, top_camera):
        with pytest.raises(ValueError, match=r"verts must have shape \(B, V, 3\)"):
            raycast(torch.zeros(3, 2), small_template.faces, top_camera)
        with pytest.raises(ValueError, match="faces index vertices"):
            raycast(small_template.verts[:4], small_template.faces, top_camera)
        with pytest.raises(ValueError, match="cannot pair 3 meshes with 2 cameras"):
            raycast(small_template.verts.expand(3, -1, -1), small_template.faces, sft.Camera.stack([top_camera, top_camera]))
        with pytest.raises(ValueError, match="finite"):
            raycast(torch.full_like(small_template.verts, float("inf")), small_template.faces, top_camera)


def test_template_texture_is_converted_once_per_template():
    from sft.render.raycast import template_texture

    template = sft.Template.grid(2.0, 3.0, 5, 7, texture_px_per_unit=16)
    first = template_texture(template)
    torch.testing.assert_close(first, template.texture_tensor(), rtol=0, atol=0)
    assert template_texture(template) is first
    assert template_texture(template, dtype=torch.float64).dtype == torch.float64
    other = sft.Template.grid(2.0, 3.0, 5, 7, texture_px_per_unit=16, texture="plain")
    assert template_texture(other) is not first
    torch.testing.assert_close(template_texture(other), other.texture_tensor(), rtol=0, atol=0)


def test_camera_rays_are_built_once_per_camera():
    """Equal cameras (each frame of a sequence brings its own copy) share one set of read-only
    rays, equal to the rays built from the camera's definition; another pose or size gets its own."""
    from sft.render.raycast import camera_rays

    def look(eye, size=24):
        return sft.Camera.look_at(eye=eye, target=(0.0, 0.0, 0.0), width=size, height=size, fov_deg=50.0)

    a, b = look((0.5, -2.0, 3.0)), look((0.5, -2.0, 3.0))
    assert a is not b
    first = camera_rays(a, 0)
    assert all(x is y for x, y in zip(first, camera_rays(b, 0)))
    assert not any(x.flags.writeable for x in first)
    origin, world, cam = _rays_world(a)
    np.testing.assert_allclose(first[0][:, :3], origin.expand(24 * 24, 3).numpy(), atol=1e-6)
    np.testing.assert_allclose(first[0][:, 3:], world.reshape(-1, 3).numpy(), rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(first[1], cam.reshape(-1, 3).numpy())
    moved, smaller = camera_rays(look((0.6, -2.0, 3.0)), 0), camera_rays(look((0.5, -2.0, 3.0), 16), 0)
    assert not np.array_equal(moved[0], first[0]) and smaller[0].shape == (16 * 16, 6)


def test_raycast_hits_are_the_renders_geometry():
    """The NumPy hits (faces, barycentrics, depth) are the exact render's, pixel for pixel."""
    from sft.render.raycast import raycast_hits

    t = sft.Template.grid(2.0, 3.0, 9, 13, texture_px_per_unit=16)
    v = t.verts.clone()
    v[:, 2] = 0.3 * torch.sin(1.5 * v[:, 1]) + 0.3
    camera = sft.Camera.look_at(eye=(0.4, -3.0, 4.0), target=(0.0, 0.0, 0.2), width=48, height=40, fov_deg=50.0)
    r = render_template(t, camera, v)
    h = raycast_hits(v, t.faces, camera)
    assert h.face_ids.shape == (40, 48) and h.bary.shape == (40, 48, 3)
    np.testing.assert_array_equal(h.face_ids, r.face_ids[0, 0].numpy())
    np.testing.assert_array_equal(h.mask, r.mask[0, 0].numpy())
    np.testing.assert_allclose(h.bary, r.bary[0].permute(1, 2, 0).numpy(), atol=1e-6)
    np.testing.assert_array_equal(h.depth.astype(np.float32), r.depth[0, 0].numpy())
    assert np.allclose(h.bary[h.mask].sum(1), 1.0) and (h.bary[~h.mask] == 0).all()
    with pytest.raises(ValueError, match="verts"):
        raycast_hits(v[:, :2], t.faces, camera)
    with pytest.raises(ValueError, match="faces"):
        raycast_hits(v[:5], t.faces, camera)


@pytest.mark.parametrize("where", ["small, in a corner", "partly out of the image", "through the camera's plane",
                                   "out of view"])
def test_raycast_hits_cast_only_where_the_mesh_can_be(where):
    """Only the rays of the projected vertices' bounding box are cast (every ray where a vertex is
    behind the camera): the hits equal the full render's wherever the mesh lies."""
    from sft.render.raycast import _covered_pixels, raycast_hits

    t = sft.Template.grid(1.0, 1.0, 6, 6, texture="plain", texture_px_per_unit=8)
    camera = sft.Camera.look_at(eye=(0.0, -0.5, 4.0), target=(0.0, 0.0, 0.0), width=40, height=32, fov_deg=50.0)
    v = t.verts.clone()
    v[:, 2] = 0.1 * torch.cos(3.0 * v[:, 0])
    if where == "small, in a corner":
        v = 0.3 * v + torch.tensor([1.2, 0.9, 0.0])
    elif where == "partly out of the image":
        v = 2.0 * v + torch.tensor([1.6, 0.0, 0.0])
    elif where == "through the camera's plane":  # a tall sheet reaching above the camera's eye
        v = torch.stack([v[:, 0], 0.3 * torch.ones(len(v)), 3.0 + 6.0 * v[:, 1]], -1)
    else:
        v = v + torch.tensor([9.0, 0.0, 0.0])
    pixels = _covered_pixels(v.numpy(), camera)
    assert (pixels is None) == (where == "through the camera's plane")
    if pixels is not None:
        assert len(pixels) < 0.5 * 40 * 32
    r = raycast(v, t.faces, camera, shade=False)
    h = raycast_hits(v, t.faces, camera)
    assert h.mask.any() == (where != "out of view")
    np.testing.assert_array_equal(h.face_ids, r.face_ids[0, 0].numpy())
    np.testing.assert_allclose(h.bary, r.bary[0].permute(1, 2, 0).numpy(), atol=1e-6)
    np.testing.assert_array_equal(h.depth.astype(np.float32), r.depth[0, 0].numpy())


def test_grey_image_against_the_renders_grey():
    """The NumPy grey image of the hits is the exact render's luminance within one grey level
    (the texture is quantised before it is sampled, not after), 0 off the cloth."""
    import cv2

    from sft.render.raycast import grey_image, raycast_hits
    from sft.texture import rgb_to_uint8

    t = sft.Template.grid(2.0, 3.0, 9, 13, texture_px_per_unit=32)
    v = t.verts.clone()
    v[:, 2] = 0.3 * torch.sin(1.5 * v[:, 1]) + 0.3  # a wave: the shading varies across the cloth
    camera = sft.Camera.look_at(eye=(0.4, -3.0, 4.0), target=(0.0, 0.0, 0.2), width=64, height=64, fov_deg=50.0)
    hits = raycast_hits(v, t.faces, camera)
    ours = grey_image(t, camera, v, hits)
    theirs = cv2.cvtColor(rgb_to_uint8(render_template(t, camera, v).rgb[0]), cv2.COLOR_RGB2GRAY)
    assert ours.dtype == np.uint8 and ours.shape == (64, 64)
    assert np.abs(ours.astype(int) - theirs.astype(int)).max() <= 1
    assert (ours[~hits.mask] == 0).all() and ours[hits.mask].std() > 5  # the texture is there
