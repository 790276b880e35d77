from __future__ import annotations

import numpy as np
import pytest
import torch

import sft
from sft.errors import InputError
from sft.texture import make_texture, rgb_to_uint8, sample_texture


class TestGrid:
    def test_smoke(self):
        t = sft.Template.grid()
        assert t.verts.shape == (651, 3) and t.faces.shape == (1200, 3) and t.uvs.shape == (651, 2)
        assert t.grid_shape == (31, 21)
        assert t.size == pytest.approx((4.0, 6.0))
        assert t.shorter_side == pytest.approx(4.0)

    def test_layout(self):
        t = sft.Template.grid(4.0, 6.0, 21, 31)
        grid = t.verts.reshape(31, 21, 3)
        assert torch.allclose(grid[0, 0], torch.tensor([-2.0, -3.0, 0.0]))
        assert torch.allclose(grid[-1, -1], torch.tensor([2.0, 3.0, 0.0]))
        assert torch.allclose(grid[0, 1] - grid[0, 0], torch.tensor([0.2, 0.0, 0.0]), atol=1e-6)
        # uv is the affine image of the rest position
        assert torch.allclose(t.uvs[:, 0] * 4.0 - 2.0, t.verts[:, 0], atol=1e-6)
        assert torch.allclose(t.uvs[:, 1] * 6.0 - 3.0, t.verts[:, 1], atol=1e-6)

    def test_orientation_counter_clockwise(self):
        t = sft.Template.grid(2.0, 3.0, 4, 5)
        p = t.verts[t.faces]
        n = torch.linalg.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        assert (n[:, 2] > 0).all()
        # total area equals the rectangle's
        assert float(0.5 * n.norm(dim=-1).sum()) == pytest.approx(6.0, rel=1e-6)

    def test_edges_and_rest_lengths(self, small_template):
        t = small_template
        nx, ny = 5, 7
        # horizontal + vertical + one diagonal per quad
        assert t.edges.shape == ((nx - 1) * ny + nx * (ny - 1) + (nx - 1) * (ny - 1), 2)
        lengths = sorted(set(np.round(t.rest_edge_lengths.numpy(), 5)))
        assert lengths == pytest.approx([0.5, np.hypot(0.5, 0.5)], abs=1e-5)

    @pytest.mark.parametrize("kwargs, match", [
        (dict(nx=1), "nx and ny"),
        (dict(width=-1.0), "positive"),
        (dict(texture="stripes"), "texture kind"),
    ])
    def test_exception(self, kwargs, match):
        with pytest.raises(ValueError, match=match):
            sft.Template.grid(**kwargs)

    def test_invalid_fields(self):
        t = sft.Template.grid(1.0, 1.0, 2, 2, texture="plain")
        with pytest.raises(ValueError, match="faces index"):
            sft.Template(t.verts, t.faces + 10, t.uvs, t.texture)
        with pytest.raises(ValueError, match=r"uvs must have shape \(4, 2\)"):
            sft.Template(t.verts, t.faces, t.uvs[:3], t.texture)
        with pytest.raises(TypeError, match="faces must be int64"):
            sft.Template(t.verts, t.faces.int(), t.uvs, t.texture)


class TestTexture:
    def test_deterministic_and_kinds(self):
        a = make_texture("textured", width=64, height=96, seed=3)
        b = make_texture("textured", width=64, height=96, seed=3)
        c = make_texture("textured", width=64, height=96, seed=4)
        assert a.shape == (96, 64, 3) and a.dtype == np.uint8
        assert np.array_equal(a, b) and not np.array_equal(a, c)
        plain = make_texture("plain", width=16, height=16)
        assert (plain == plain[0, 0]).all()
        # feature-rich: strong local contrast everywhere, unlike the plain one
        assert a.std() > 20

    def test_sample_orientation(self):
        # 2 x 2 texture: top row red/green, bottom row blue/white. v = 1 is the top row.
        tex = torch.tensor([[[1, 0], [0, 1]], [[0, 1], [0, 1]], [[0, 0], [1, 1]]], dtype=torch.float32)
        uv = torch.tensor([[[0.25, 0.75], [0.75, 0.75], [0.25, 0.25], [0.75, 0.25]]])
        out = sample_texture(tex, uv)[0]
        expected = torch.tensor([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], dtype=torch.float32)
        assert torch.allclose(out, expected)

    def test_rgb_to_uint8(self):
        levels = torch.arange(256, dtype=torch.float32) / 255.0
        img = torch.stack([levels, levels.flip(0), levels]).reshape(3, 16, 16)
        out = rgb_to_uint8(img)
        assert out.shape == (16, 16, 3) and out.dtype == np.uint8
        assert np.array_equal(out[..., 0].ravel(), np.arange(256))  # every level survives the round trip
        # rounded to the nearest level (not truncated), clipped outside [0, 1]
        odd = torch.tensor([0.4999 / 255, 0.5001 / 255, 254.6 / 255, -0.2, 1.7]).reshape(1, 1, 5).expand(3, 1, 5)
        assert rgb_to_uint8(odd)[0, :, 0].tolist() == [0, 1, 255, 0, 255]
        with pytest.raises(ValueError, match=r"rgb must be a \(3, H, W\) tensor, got \(1, 4, 4\)"):
            rgb_to_uint8(torch.zeros(1, 4, 4))
        with pytest.raises(ValueError, match="got ndarray"):
            rgb_to_uint8(np.zeros((3, 4, 4)))

    def test_gradcheck(self):
        tex = torch.rand(3, 5, 4, dtype=torch.float64, requires_grad=True)
        uv = (torch.rand(1, 6, 2, dtype=torch.float64) * 0.8 + 0.1).requires_grad_()
        assert torch.autograd.gradcheck(sample_texture, (tex, uv))


class TestIO:
    @pytest.mark.parametrize("suffix", [".obj", ".ply"])
    def test_round_trip(self, tmp_path, small_template, suffix):
        t = small_template
        verts = t.verts + torch.randn_like(t.verts) * 0.1
        path = t.save(tmp_path / f"cloth{suffix}", verts=verts)
        back = sft.Template.load(path)
        assert torch.allclose(back.verts, verts, atol=1e-6)
        assert torch.equal(back.faces, t.faces)
        assert torch.allclose(back.uvs, t.uvs, atol=1e-6)
        assert torch.equal(back.texture, t.texture)
        assert back.grid_shape == t.grid_shape

    def test_no_partial_files(self, tmp_path, small_template):
        small_template.save(tmp_path / "m.obj")
        assert sorted(p.name for p in tmp_path.iterdir()) == ["m.obj", "m.obj.mtl", "m_texture.png"]

    def test_seams_are_split(self, tmp_path):
        # Two triangles sharing an edge whose UVs differ across it: vertices 1 and 2 must split.
        (tmp_path / "seam.obj").write_text(
            "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\n"
            "vt 0 0\nvt 0.5 0\nvt 0 0.5\nvt 0.6 0\nvt 1 1\nvt 0 0.6\n"
            "f 1/1 2/2 3/3\nf 2/4 4/5 3/6\n"
        )
        t = sft.Template.load(tmp_path / "seam.obj")
        assert t.num_verts == 6 and t.num_faces == 2
        assert torch.allclose(t.verts[t.faces].reshape(-1, 3)[[1, 3]], torch.tensor([[1.0, 0, 0], [1.0, 0, 0]]))

    def test_exception(self, tmp_path):
        with pytest.raises(InputError, match="no such mesh file"):
            sft.Template.load(tmp_path / "missing.obj")
        (tmp_path / "nouv.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
        with pytest.raises(InputError, match="nouv.obj: the mesh has no UV"):
            sft.Template.load(tmp_path / "nouv.obj")
        (tmp_path / "quad.obj").write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nf 1/1 2/2 3/3 4/4\n")
        with pytest.raises(InputError, match=r"quad.obj:9: face with 4 vertices"):
            sft.Template.load(tmp_path / "quad.obj")
        (tmp_path / "x.stl").write_text("solid x\nendsolid x\n")
        with pytest.raises(InputError, match="unsupported mesh format"):
            sft.Template.load(tmp_path / "x.stl")
        with pytest.raises(ValueError, match="must be finite"):
            sft.Template.grid(1, 1, 2, 2).save(tmp_path / "nan.obj", verts=torch.full((4, 3), float("nan")))
