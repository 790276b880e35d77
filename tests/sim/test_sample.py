from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import sft
from sft.sim import PRESETS, ClothScene, Preset, SimResult, SimSettings, get_preset, simulate_sample


def _edge_stretch(verts: np.ndarray, template: sft.Template) -> float:
    """Largest relative edge elongation against the rest shape (a slow, obviously right loop)."""
    rest = template.verts.double().numpy()
    worst = 0.0
    for a, b in template.edges.tolist():
        worst = max(worst, np.linalg.norm(verts[a] - verts[b]) / np.linalg.norm(rest[a] - rest[b]) - 1.0)
    return worst


class TestSimulateSample:
    @pytest.mark.parametrize("preset", ["paper", "folds"])
    def test_smoke(self, tiny_template, preset):
        result = simulate_sample(tiny_template, np.random.default_rng(3), preset=preset)
        assert isinstance(result, SimResult)
        assert result.verts.shape == (48, 3) and result.verts.dtype == np.float32
        assert result.settled and result.steps > 0 and result.seconds > 0 and result.preset == preset
        assert result.intersecting == 0 and result.attempts >= 1
        lo, hi = PRESETS[preset].grasps
        assert lo <= len(result.grasps) <= hi
        for g in result.grasps:
            assert 0 <= g["vertex"] < 48 and g["kind"] in ("bezier", "random")
            assert g["move_steps"] > 0 and g["settle_steps"] > 0
        json.dumps(result.grasps)  # serialisable as they are

    def test_physical(self, tiny_template):
        settings = SimSettings()
        radius = settings.radius * tiny_template.shorter_side / 4
        scene = ClothScene(tiny_template, settings)
        for seed in range(3):
            result = simulate_sample(tiny_template, np.random.default_rng(seed), scene=scene)
            verts = result.verts.astype(np.float64)
            assert result.settled
            assert _edge_stretch(verts, tiny_template) < 0.03
            assert verts[:, 2].min() >= -radius
            assert np.all(np.isfinite(verts))

    def test_deterministic(self, tiny_template):
        a = simulate_sample(tiny_template, np.random.default_rng(11), preset="folds")
        b = simulate_sample(tiny_template, np.random.default_rng(11), preset="folds")
        assert a.verts.tobytes() == b.verts.tobytes() and a.grasps == b.grasps and a.steps == b.steps
        c = simulate_sample(tiny_template, np.random.default_rng(12), preset="folds")
        assert a.verts.tobytes() != c.verts.tobytes()

    def test_scene_reuse_equals_fresh_scene(self, tiny_template):
        scene = ClothScene(tiny_template)
        simulate_sample(tiny_template, np.random.default_rng(5), preset="folds", scene=scene)  # dirty it
        reused = simulate_sample(tiny_template, np.random.default_rng(6), preset="folds", scene=scene)
        fresh = simulate_sample(tiny_template, np.random.default_rng(6), preset="folds")
        assert reused.verts.tobytes() == fresh.verts.tobytes() and reused.grasps == fresh.grasps

    def test_scale_invariance(self, tiny_template):
        # The 1 x 1.4 cloth is simulated as the 4 x 5.6 one, scaled by 1/4.
        big = sft.Template.grid(4.0, 5.6, 6, 8, texture_px_per_unit=2)
        small = simulate_sample(tiny_template, np.random.default_rng(2))
        large = simulate_sample(big, np.random.default_rng(2))
        np.testing.assert_allclose(small.verts * 4.0, large.verts, rtol=0, atol=1e-5)
        assert small.grasps[0]["distance"] * 4.0 == pytest.approx(large.grasps[0]["distance"])

    def test_exception(self, tiny_template):
        rng = np.random.default_rng(0)
        with pytest.raises(ValueError, match="unknown preset 'crumpled'; available presets: crumple, folds, paper"):
            simulate_sample(tiny_template, rng, preset="crumpled")
        with pytest.raises(TypeError, match="numpy.random.Generator"):
            simulate_sample(tiny_template, 0)
        t = tiny_template
        with pytest.raises(ValueError, match="not a vertex grid"):
            simulate_sample(sft.Template(t.verts, t.faces, t.uvs, t.texture), rng)
        scene = ClothScene(tiny_template)
        with pytest.raises(ValueError, match="settings differ from the scene's"):
            simulate_sample(tiny_template, rng, settings=SimSettings(friction=0.2), scene=scene)
        other = sft.Template.grid(1.0, 1.4, 5, 8, texture_px_per_unit=8)
        with pytest.raises(ValueError, match="scene was built for another template"):
            simulate_sample(other, rng, scene=scene)

    def test_attempts(self, tiny_template, monkeypatch):
        from sft.sim import sample

        calls = []

        def crossing_once(verts, faces):
            calls.append(1)
            return np.array([[0, 5]]) if len(calls) == 1 else np.zeros((0, 2), dtype=np.int64)

        monkeypatch.setattr(sample, "self_intersections", crossing_once)
        redrawn = simulate_sample(tiny_template, np.random.default_rng(4))
        assert redrawn.attempts == 2 and redrawn.intersecting == 0
        # the second attempt is the next draw from the same generator
        monkeypatch.setattr(sample, "self_intersections", lambda v, f: np.zeros((0, 2), dtype=np.int64))
        rng = np.random.default_rng(4)
        simulate_sample(tiny_template, rng)
        second = simulate_sample(tiny_template, rng)
        assert second.verts.tobytes() == redrawn.verts.tobytes()
        monkeypatch.setattr(sample, "self_intersections", lambda v, f: np.array([[0, 5]]))
        stuck = simulate_sample(tiny_template, np.random.default_rng(4), attempts=2)
        assert stuck.attempts == 2 and stuck.intersecting == 1
        with pytest.raises(ValueError, match="attempts must be an integer >= 1"):
            simulate_sample(tiny_template, np.random.default_rng(4), attempts=0)

    def test_same_bytes_in_another_process(self, tiny_template):
        code = textwrap.dedent(
            """
            import hashlib, numpy as np, sft
            from sft.sim import simulate_sample
            t = sft.Template.grid(1.0, 1.4, 6, 8, texture_px_per_unit=8)
            r = simulate_sample(t, np.random.default_rng(21), preset="paper")
            print(hashlib.sha256(r.verts.tobytes()).hexdigest())
            """
        )
        env = dict(os.environ, OMP_NUM_THREADS="1")
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
        here = simulate_sample(tiny_template, np.random.default_rng(21), preset="paper")
        assert out.stdout.strip().splitlines()[-1] == hashlib.sha256(here.verts.tobytes()).hexdigest()


class TestPresets:
    def test_presets(self):
        assert set(PRESETS) == {"paper", "folds", "crumple"}
        paper, folds = PRESETS["paper"], PRESETS["folds"]
        assert paper.distance == (1.0, 3.5) and paper.lift == (0.1, 0.3) and paper.grasps == (1, 1)
        assert folds.grasps == (1, 3) and folds.lift[0] > paper.lift[1]
        assert get_preset(paper) is paper and get_preset("folds") is folds
        json.dumps(folds.to_dict())

    def test_exception(self):
        with pytest.raises(ValueError, match="kinds probabilities must be >= 0 and sum to 1"):
            Preset(name="x", kinds={"bezier": 0.7})
        with pytest.raises(ValueError, match="grasps must be integers 1 <= min <= max"):
            Preset(name="x", grasps=(2, 1))
        with pytest.raises(TypeError, match="preset must be a preset name or a Preset"):
            get_preset(3)
