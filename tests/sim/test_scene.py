from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch

import sft
from sft.sim import REFERENCE_SIDE, ClothScene, SimSettings


def _flex_positions(scene: ClothScene) -> np.ndarray:
    """(V, 3) flex vertex positions in MuJoCo's own order, template units."""
    mujoco.mj_forward(scene.model, scene.data)
    return scene.data.flexvert_xpos.copy() * scene.scale


class TestPermutation:
    @pytest.mark.parametrize("name", ["tiny_template", "uneven_template"])
    def test_flex_matches_template_after_reset(self, name, request):
        template = request.getfixturevalue(name)
        scene = ClothScene(template)
        scene.reset(np.random.default_rng(0))
        rest = template.verts.double().numpy()
        r = scene.settings.radius * scene.scale
        noise = scene.settings.height_noise * scene.scale
        flex = _flex_positions(scene)
        # Through the permutation, flex vertex perm[t] is template vertex t ...
        got = flex[scene.perm]
        assert np.allclose(got[:, :2], rest[:, :2], atol=1e-9)
        assert np.all(got[:, 2] >= r - 1e-12) and np.all(got[:, 2] <= r + noise + 1e-12)
        assert np.allclose(scene.vertices(), got, atol=1e-12)
        # ... and MuJoCo's grid runs y fastest: flex k = i * ny + j.
        ny, nx = template.grid_shape
        k = np.arange(nx * ny)
        i, j = k // ny, k % ny
        assert np.allclose(flex[:, :2], rest[j * nx + i, :2], atol=1e-9)

    def test_reference_frame(self, tiny_template):
        scene = ClothScene(tiny_template)
        assert scene.scale == pytest.approx(tiny_template.shorter_side / REFERENCE_SIDE) == pytest.approx(0.25)
        assert scene.grid_shape == (8, 6) and scene.num_verts == 48

    def test_height_noise_is_seeded(self, tiny_template):
        scene = ClothScene(tiny_template)
        scene.reset(np.random.default_rng(7))
        a = scene.vertices()
        scene.reset(np.random.default_rng(8))
        b = scene.vertices()
        scene.reset(np.random.default_rng(7))
        assert np.array_equal(scene.vertices(), a) and not np.array_equal(a, b)


class TestGrasp:
    def test_patch(self):
        scene = ClothScene(sft.Template.grid(texture_px_per_unit=4))  # 21 x 31, spacing 0.2
        centre = 10 * 21 + 5
        assert sorted(scene.patch(centre).tolist()) == sorted([centre, centre - 1, centre + 1, centre - 21, centre + 21])
        assert sorted(scene.patch(0).tolist()) == [0, 1, 21]

    def test_lift_a_corner(self, tiny_template):
        scene = ClothScene(tiny_template)
        scene.reset(np.random.default_rng(0))
        start = scene.vertices()[0]
        scene.grasp(0)
        target = start + np.array([0.0, 0.0, 0.2])
        for t in np.linspace(0.0, 1.0, 40)[1:]:
            scene.move_grasp(start + t * (target - start))
            scene.step()
        scene.step(20)
        assert np.linalg.norm(scene.vertices()[0] - target) < 0.02
        scene.release()
        steps, settled = scene.settle()
        assert settled and 0 < steps <= scene.settings.max_settle_steps
        assert scene.vertices()[0, 2] < start[2] + 0.02  # fell back down

    def test_exception(self, tiny_template):
        scene = ClothScene(tiny_template)
        scene.reset(np.random.default_rng(0))
        with pytest.raises(RuntimeError, match="call grasp"):
            scene.move_grasp([0.0, 0.0, 1.0])
        with pytest.raises(ValueError, match=r"vertex index must lie in \[0, 48\)"):
            scene.grasp(48)
        with pytest.raises(TypeError, match="vertex index must be an integer"):
            scene.grasp(1.5)
        scene.grasp(3)
        with pytest.raises(ValueError, match=r"finite \(3,\) position"):
            scene.move_grasp([0.0, 1.0])
        with pytest.raises(TypeError, match="numpy.random.Generator"):
            scene.reset(3)


class TestTemplates:
    def test_non_grid_template(self, tiny_template):
        t = tiny_template
        mesh = sft.Template(t.verts, t.faces, t.uvs, t.texture)  # same mesh, no grid_shape
        with pytest.raises(ValueError, match=r"not a vertex grid \(template.grid_shape is None\)"):
            ClothScene(mesh)

    def test_deformed_rest_shape(self, tiny_template):
        bumped = tiny_template.verts.clone()
        bumped[:, 2] += 0.1 * torch.sin(bumped[:, 0] * 3)
        with pytest.raises(ValueError, match="not a flat, regular, axis-aligned grid"):
            ClothScene(tiny_template.with_verts(bumped))

    def test_translated_grid(self, tiny_template):
        moved = tiny_template.with_verts(tiny_template.verts + torch.tensor([1.0, -2.0, 0.0]))
        scene = ClothScene(moved)
        scene.reset(np.random.default_rng(0))
        assert np.allclose(scene.vertices()[:, :2], moved.verts[:, :2].double().numpy(), atol=1e-6)


class TestSettings:
    def test_defaults_and_dict(self):
        s = SimSettings()
        assert s.timestep > 0 and s.cone == "elliptic"
        d = s.to_dict()
        assert d["contact_solref"] == list(s.contact_solref)
        assert SimSettings(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}) == s
        assert s.replace(friction=0.3).friction == 0.3

    @pytest.mark.parametrize(
        "change, message",
        [
            ({"radius": -0.1}, "radius must be a positive number"),
            ({"poisson": 0.5}, r"poisson must be a number in \[0, 0.5\)"),
            ({"iterations": 0}, "iterations must be an integer >= 1"),
            ({"cone": "round"}, "cone must be one of"),
            ({"grasp_solref": (0.1,)}, "grasp_solref must be 2 positive numbers"),
            ({"settle_timestep": 0.001}, "settle_timestep .* must be >= timestep"),
            ({"settle_quantile": 0.0}, r"settle_quantile must be a number in \(0, 1\]"),
        ],
    )
    def test_exception(self, change, message):
        with pytest.raises(ValueError, match=message):
            SimSettings(**change)

    def test_type_errors(self, tiny_template):
        with pytest.raises(TypeError, match="friction must be a non-negative number"):
            SimSettings(friction="high")
        with pytest.raises(TypeError, match="settings must be a SimSettings"):
            ClothScene(tiny_template, {"radius": 0.1})

    def test_importable_where_they_were(self):
        """The settings live in sft.sim.settings; sft.sim and sft.sim.scene still give the same objects."""
        import sft.sim
        import sft.sim.scene
        import sft.sim.settings

        for name in ("SimSettings", "REFERENCE_SIDE"):
            assert getattr(sft.sim, name) is getattr(sft.sim.scene, name) is getattr(sft.sim.settings, name)
        assert sft.sim.ClothScene is ClothScene and set(sft.sim.scene.__all__) == {"REFERENCE_SIDE", "SimSettings", "ClothScene"}
