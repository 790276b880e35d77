"""The ``crumple`` preset (drag, fold, drop), the scene's ``place``/``fall`` and the ``arc``/``drag`` moves."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from scipy.spatial import ConvexHull

import sft
from sft.errors import InputError
from sft.sim import PRESETS, ClothScene, Preset, SimSettings, flipped_fraction, get_preset, self_intersections, simulate_sample
from sft.sim.trajectories import arc, drag

START = np.array([0.3, -0.2, 0.03])


@pytest.fixture(scope="module")
def cloth() -> sft.Template:
    """A 1 x 1.5 cloth with 9 x 13 vertices: the reference cloth's shape at a quarter of its size."""
    return sft.Template.grid(1.0, 1.5, 9, 13, texture_px_per_unit=8)


@pytest.fixture(scope="module")
def scene(cloth) -> ClothScene:
    return ClothScene(cloth)


def _forced(mode: str) -> Preset:
    return dataclasses.replace(get_preset("crumple"), modes={mode: 1.0})


def _footprint(verts: np.ndarray) -> float:
    """Area of the convex hull of the cloth seen from above."""
    return float(ConvexHull(verts[:, :2]).volume)


def _assert_settled_and_sound(result, scene: ClothScene, template: sft.Template) -> None:
    s = scene.settings
    verts = result.verts.astype(np.float64)
    assert result.settled and result.intersecting == 0 and np.all(np.isfinite(verts))
    # the settle criterion: the 98% quantile of the vertex speeds under settle_speed (template units)
    assert np.quantile(scene.speeds(), s.settle_quantile) < s.settle_speed * scene.scale
    assert verts[:, 2].min() >= -s.radius * scene.scale  # the quality report's below-table bound
    assert len(self_intersections(verts, template.faces.numpy())) == 0
    assert sft.sim.edge_stretch(verts, template) < 0.03


class TestPreset:
    def test_smoke(self):
        crumple = get_preset("crumple")
        assert crumple is PRESETS["crumple"] and crumple.name == "crumple"
        assert set(crumple.modes) == {"drag", "fold", "drop"}
        assert all(p == pytest.approx(1 / 3) for p in crumple.modes.values())
        assert crumple.drop_height == (2.0, 6.0)  # 0.5-1.5 shorter sides of the reference cloth
        assert PRESETS["paper"].modes is None and PRESETS["folds"].modes is None
        d = crumple.to_dict()
        assert json.loads(json.dumps(d)) == d and d["drop_height"] == [2.0, 6.0]
        assert Preset(**{**d, "name": "again"}).modes == crumple.modes

    @pytest.mark.parametrize(
        "change, message",
        [
            ({"modes": {"toss": 1.0}}, "modes must map some of drag, fold, drop"),
            ({"modes": {"drag": 0.5, "fold": 0.4}}, "modes probabilities must be >= 0 and sum to 1"),
            ({"modes": {"drag": 1.5, "fold": -0.5}}, "modes probabilities must be >= 0 and sum to 1"),
            ({"fold_reach": (0.5, 1.2)}, r"fold_reach must lie in \(0, 1\]"),
            ({"drop_height": (3.0, 2.0)}, "drop_height must be a range 0 <= min <= max"),
            ({"drop_tilt": 4.0}, r"drop_tilt must be an angle in \[0, pi\]"),
            ({"fold_corner": 1.5}, r"fold_corner must lie in \[0, 1\]"),
            ({"drop_drag": -1.0}, "drop_drag must be a non-negative number"),
        ],
    )
    def test_exception(self, change, message):
        with pytest.raises(InputError, match=message):
            dataclasses.replace(get_preset("crumple"), **change)

    def test_unknown_name_lists_crumple(self):
        with pytest.raises(InputError, match="unknown preset 'crumpled'; available presets: crumple, folds, paper"):
            get_preset("crumpled")


class TestModes:
    def test_drag(self, cloth, scene):
        result = simulate_sample(cloth, np.random.default_rng(0), preset=_forced("drag"), scene=scene)
        assert result.mode == "drag" and result.preset == "crumple" and len(result.grasps) == 1
        g = result.grasps[0]
        assert g["kind"] == "drag" and g["move_steps"] > 0 and g["settle_steps"] > 0
        crumple = get_preset("crumple")
        assert crumple.drag_distance[0] * scene.scale - 1e-9 <= g["distance"] <= crumple.drag_distance[1] * scene.scale + 1e-9
        _assert_settled_and_sound(result, scene, cloth)
        # pulled along the table, not lifted off it: the cloth moved but lies low
        rest = cloth.verts.double().numpy()
        assert np.linalg.norm(result.verts - rest, axis=1).mean() > 0.1 * cloth.shorter_side
        assert result.verts[:, 2].max() < 0.3 * cloth.shorter_side

    def test_fold(self, cloth, scene):
        result = simulate_sample(cloth, np.random.default_rng(1), preset=_forced("fold"), scene=scene)
        assert result.mode == "fold" and result.grasps[0]["kind"] == "arc"
        assert result.grasps[0]["grasp"] in ("corner", "edge")
        _assert_settled_and_sound(result, scene, cloth)
        # a flap lies upside down on the cloth
        assert flipped_fraction(result.verts, cloth.faces.numpy()) > 0.05

    def test_fold_corner_and_edge(self, cloth, scene):
        ny, nx = cloth.grid_shape
        corners = {0, nx - 1, (ny - 1) * nx, ny * nx - 1}
        for fold_corner, want in ((1.0, "corner"), (0.0, "edge")):
            preset = dataclasses.replace(_forced("fold"), fold_corner=fold_corner)
            result = simulate_sample(cloth, np.random.default_rng(2), preset=preset, scene=scene, attempts=1)
            g = result.grasps[0]
            assert g["grasp"] == want and (g["vertex"] in corners) == (want == "corner")

    def test_drop(self, cloth, scene):
        result = simulate_sample(cloth, np.random.default_rng(0), preset=_forced("drop"), scene=scene)
        assert result.mode == "drop"
        g = result.grasps[0]
        assert g["kind"] == "drop" and g["fall_steps"] > 0 and g["settle_steps"] > 0
        side = cloth.shorter_side
        assert 0.5 * side <= g["height"] <= 1.5 * side
        _assert_settled_and_sound(result, scene, cloth)
        # crumpled: piled up well above a flat cloth, on far less of the table than the cloth's area
        verts = result.verts.astype(np.float64)
        radius = scene.settings.radius * scene.scale
        assert verts[:, 2].max() > 10 * radius and verts[:, 2].std() > 0.02 * side
        assert _footprint(verts) < 0.8 * _footprint(cloth.verts.double().numpy())

    def test_modes_drawn(self, cloth, scene):
        # the real preset draws every mode (1/3 each); the draws are cheap to see from the mode alone
        seen = {simulate_sample(cloth, np.random.default_rng(seed), preset="crumple", scene=scene).mode for seed in range(6)}
        assert seen <= {"drag", "fold", "drop"} and len(seen) >= 2


class TestAttempts:
    def test_unsettled_is_drawn_again(self, cloth, monkeypatch):
        # a preset with modes draws a cloth that did not settle again; paper and folds keep it
        settle = ClothScene.settle
        monkeypatch.setattr(ClothScene, "settle", lambda self, *a, **k: (settle(self, 3, **k)[0], False))
        redrawn = simulate_sample(cloth, np.random.default_rng(0), preset=_forced("drag"), attempts=2)
        assert redrawn.attempts == 2 and not redrawn.settled
        kept = simulate_sample(cloth, np.random.default_rng(0), preset="paper", attempts=2)
        assert kept.attempts == 1 and not kept.settled

    def test_sunk_is_drawn_again(self, cloth, monkeypatch):
        from sft.sim import sample

        run, calls = sample._run_modes, []

        def sunk_once(scene, recipe, rng):
            out = run(scene, recipe, rng)
            calls.append(1)
            if len(calls) == 1:  # the first attempt's cloth ends up pressed 2 radii into the table
                scene.place(scene.vertices() - np.array([0.0, 0.0, 3.0 * scene.settings.radius * scene.scale]))
            return out

        monkeypatch.setattr(sample, "_run_modes", sunk_once)
        redrawn = simulate_sample(cloth, np.random.default_rng(0), preset=_forced("drag"))
        assert redrawn.attempts == 2 and redrawn.verts[:, 2].min() > -SimSettings().radius * cloth.shorter_side / 4
        monkeypatch.setattr(sample, "_run_modes", run)
        rng = np.random.default_rng(0)
        simulate_sample(cloth, rng, preset=_forced("drag"))
        second = simulate_sample(cloth, rng, preset=_forced("drag"))
        assert second.verts.tobytes() == redrawn.verts.tobytes()  # the next draw of the same generator


class TestDeterminism:
    def test_deterministic(self, cloth):
        a = simulate_sample(cloth, np.random.default_rng(7), preset=_forced("drop"))
        b = simulate_sample(cloth, np.random.default_rng(7), preset=_forced("drop"))
        assert a.verts.tobytes() == b.verts.tobytes() and a.grasps == b.grasps and a.steps == b.steps
        c = simulate_sample(cloth, np.random.default_rng(8), preset=_forced("drop"))
        assert a.verts.tobytes() != c.verts.tobytes()

    def test_scene_reuse_equals_fresh_scene(self, cloth):
        scene = ClothScene(cloth)
        simulate_sample(cloth, np.random.default_rng(5), preset=_forced("drop"), scene=scene)  # dirty it
        reused = simulate_sample(cloth, np.random.default_rng(6), preset=_forced("fold"), scene=scene)
        fresh = simulate_sample(cloth, np.random.default_rng(6), preset=_forced("fold"))
        assert reused.verts.tobytes() == fresh.verts.tobytes() and reused.grasps == fresh.grasps

    def test_scale_invariance(self, cloth):
        big = sft.Template.grid(4.0, 6.0, 9, 13, texture_px_per_unit=2)
        small = simulate_sample(cloth, np.random.default_rng(3), preset="crumple")
        large = simulate_sample(big, np.random.default_rng(3), preset="crumple")
        assert small.mode == large.mode
        np.testing.assert_allclose(small.verts * 4.0, large.verts, rtol=0, atol=1e-4)


class TestScene:
    def test_place(self, cloth):
        scene = ClothScene(cloth)
        scene.reset(np.random.default_rng(0))
        pose = cloth.verts.double().numpy() + np.array([0.1, -0.2, 0.5])
        scene.grasp(0)
        scene.place(pose)
        assert scene.grasped is None
        np.testing.assert_allclose(scene.vertices(), pose, rtol=0, atol=1e-12)
        assert np.all(scene.speeds() == 0.0)
        with pytest.raises(ValueError, match=r"verts must be finite with shape \(117, 3\)"):
            scene.place(pose[:-1])

    def test_fall(self, cloth):
        # a flat cloth let go 0.5 above the table lands flat, at the rest height, and comes to rest
        scene = ClothScene(cloth)
        s = scene.settings
        scene.reset(np.random.default_rng(0))
        height = 0.5
        scene.place(cloth.verts.double().numpy() + np.array([0.0, 0.0, height]))
        scene.release()
        steps, landed = scene.fall(500, min_timestep=0.002, drag=5.0)
        assert landed and steps > 0
        assert scene.model.opt.timestep == s.timestep and scene._drag == s.settle_drag  # both restored
        # free fall under drag 5 through 0.5 (12.5 radii at this scale) takes more than one step
        assert scene.data.time > np.sqrt(2 * height / (s.gravity * scene.scale))
        n, settled = scene.settle()
        verts = scene.vertices()
        assert settled
        np.testing.assert_allclose(verts[:, 2], s.radius * scene.scale, atol=0.5 * s.radius * scene.scale)

    def test_exception(self, cloth):
        scene = ClothScene(cloth)
        scene.reset(np.random.default_rng(0))
        with pytest.raises(ValueError, match="min_timestep must lie in"):
            scene.fall(10, min_timestep=0.5)
        with pytest.raises(ValueError, match="drag must be a non-negative number"):
            scene.fall(10, min_timestep=0.002, drag=-1.0)
        with pytest.raises(ValueError, match="max_timestep must be at least settings.timestep"):
            scene.settle(10, max_timestep=0.001)


class TestArc:
    def test_ends_and_apex(self):
        target = START + np.array([1.5, 0.8, 0.0])
        traj = arc(START, target, lift=0.7, middle=0.4)
        wp = traj.waypoints
        assert traj.kind == "arc" and np.array_equal(wp[0], START)
        np.testing.assert_allclose(wp[-1], target, atol=1e-12)
        assert traj.distance == pytest.approx(np.hypot(1.5, 0.8)) and traj.lift == 0.7
        assert wp[:, 2].max() - START[2] == pytest.approx(0.7, rel=2e-3)
        apex = np.array(traj.params["apex"])
        np.testing.assert_allclose(apex[:2], START[:2] + 0.4 * (target[:2] - START[:2]))

    def test_floor(self):
        traj = arc(START, [1.0, 0.0, 0.0], lift=0.5, floor=lambda xy: 0.2)
        assert traj.waypoints[-1, 2] == pytest.approx(0.2)

    def test_exception(self):
        with pytest.raises(ValueError, match="lift must be a non-negative number"):
            arc(START, START, lift=-1.0)
        with pytest.raises(ValueError, match=r"middle must lie within \[0, 1\]"):
            arc(START, START, lift=1.0, middle=1.5)


class TestDrag:
    @pytest.mark.parametrize("scale", [1.0, 0.1])
    def test_ranges(self, scale):
        for seed in range(20):
            traj = drag(np.random.default_rng(seed), START * scale, scale=scale, direction=[0.0, 1.0], spread=0.5,
                        distance=(1.0, 2.0), lift=(0.05, 0.2), bend=(0.0, 0.6))  # fmt: skip
            wp = traj.waypoints
            assert traj.kind == "drag" and np.array_equal(wp[0], START * scale)
            assert 1.0 * scale - 1e-12 <= traj.distance <= 2.0 * scale + 1e-12
            assert np.linalg.norm(wp[-1, :2] - wp[0, :2]) == pytest.approx(traj.distance)
            assert abs(traj.params["heading"] - np.pi / 2) <= 0.5 + 1e-12 and abs(traj.params["bend"]) <= 0.6
            assert wp[-1, 2] == pytest.approx(START[2] * scale)
            z = wp[:, 2] - START[2] * scale
            assert z.min() >= -1e-12 and z.max() <= traj.lift + 1e-12
            assert 0.05 * scale <= traj.lift <= 0.2 * scale and z.max() == pytest.approx(traj.lift, rel=1e-3)
            # the grasp never jumps: steps below the mean speed's 1.875x peak, times the timestep, plus slack
            assert np.linalg.norm(np.diff(wp, axis=0), axis=1).max() < 2.0 * 2.0 * scale * 0.016 * 1.5

    def test_exception(self):
        rng = np.random.default_rng(0)
        with pytest.raises(ValueError, match="direction must be a finite, non-zero"):
            drag(rng, START, direction=[0.0, 0.0])
        with pytest.raises(ValueError, match=r"spread must lie in \[0, pi\]"):
            drag(rng, START, spread=4.0)
        with pytest.raises(TypeError, match="numpy.random.Generator"):
            drag(0, START)


@pytest.mark.slow
class TestTemplates:
    """Every preset on templates of other aspect ratios, sizes and vertex counts."""

    @pytest.mark.parametrize("shape", [(0.3, 0.3, 11, 11), (2.0, 5.0, 11, 25), (6.0, 9.0, 15, 21)])
    @pytest.mark.parametrize("preset", ["paper", "folds", "drag", "fold", "drop"])
    def test_smoke(self, shape, preset):
        template = sft.Template.grid(*shape, texture_px_per_unit=4)
        scene = ClothScene(template)
        recipe = preset if preset in PRESETS else _forced(preset)
        result = simulate_sample(template, np.random.default_rng(0), preset=recipe, scene=scene)
        _assert_settled_and_sound(result, scene, template)
        assert result.mode == ("" if preset in PRESETS else preset)

