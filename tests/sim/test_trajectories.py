from __future__ import annotations

import json

import numpy as np
import pytest

from sft.sim.trajectories import Trajectory, bezier, minimum_jerk, random_steps

START = np.array([0.3, -0.2, 0.03])


class TestMinimumJerk:
    def test_ends_and_symmetry(self):
        u = np.linspace(0.0, 1.0, 101)
        s = minimum_jerk(u)
        assert s[0] == 0.0 and s[-1] == 1.0 and s[50] == pytest.approx(0.5)
        assert np.all(np.diff(s) >= 0)
        assert np.allclose(s + s[::-1], 1.0)

    def test_starts_and_stops_at_rest(self):
        h = 1e-4
        for u in (0.0, 1.0 - h):
            assert (minimum_jerk(u + h) - minimum_jerk(u)) / h == pytest.approx(0.0, abs=1e-6)
        # peak speed of the profile is 15/8 of the mean
        assert (minimum_jerk(0.5 + h) - minimum_jerk(0.5 - h)) / (2 * h) == pytest.approx(1.875, rel=1e-6)


class TestBezier:
    @pytest.mark.parametrize("scale", [1.0, 0.1])
    def test_ends_distance_and_apex(self, scale):
        for seed in range(20):
            traj = bezier(np.random.default_rng(seed), START * scale, scale=scale)
            wp = traj.waypoints
            assert isinstance(traj, Trajectory) and traj.kind == "bezier"
            assert wp.ndim == 2 and wp.shape[1] == 3 and len(traj) == wp.shape[0] >= 2
            assert np.array_equal(wp[0], START * scale)
            planar = np.linalg.norm(wp[-1, :2] - wp[0, :2])
            assert 1.0 * scale - 1e-12 <= planar <= 3.5 * scale + 1e-12
            assert planar == pytest.approx(traj.distance)
            assert wp[-1, 2] == pytest.approx(START[2] * scale)
            # Ends at one height: the lifted middle point is the apex, lift in the range times scale.
            assert 0.1 * scale <= traj.lift <= 0.3 * scale
            apex = wp[:, 2].max() - wp[0, 2]
            assert apex <= traj.lift + 1e-12
            assert apex == pytest.approx(traj.lift, rel=2e-3)

    def test_middle_point_between_ends(self):
        traj = bezier(np.random.default_rng(3), START, middle=(0.4, 0.4), lift=(0.2, 0.2))
        p0, p2 = traj.waypoints[0], traj.waypoints[-1]
        mid = np.array(traj.params["apex"])
        assert np.allclose(mid[:2], p0[:2] + 0.4 * (p2[:2] - p0[:2]))
        assert mid[2] == pytest.approx(p0[2] + 0.2)
        # the curve passes through the middle point: B(1/2) = (p0 + 2c + p2) / 4 with c = 2m - (p0 + p2) / 2
        dist = np.linalg.norm(traj.waypoints - mid, axis=1).min()
        assert dist < 0.05 * traj.distance

    def test_target_among_candidates(self):
        rng = np.random.default_rng(0)
        cands = np.array([[0.3, 0.1, 0.0], [2.3, -0.2, 0.5], [9.0, 9.0, 0.0]])
        traj = bezier(rng, START, targets=cands)
        assert np.allclose(traj.waypoints[-1], [2.3, -0.2, START[2]])  # the only candidate in range, at start height

    def test_floor_lifts_the_end(self):
        traj = bezier(np.random.default_rng(1), START, floor=lambda xy: 0.5)
        assert traj.waypoints[-1, 2] == pytest.approx(0.5)
        assert traj.waypoints[:, 2].max() >= 0.5 + 0.1 - 0.01

    def test_speed_sets_the_number_of_waypoints(self):
        slow = bezier(np.random.default_rng(2), START, speed=1.0, timestep=0.01)
        fast = bezier(np.random.default_rng(2), START, speed=4.0, timestep=0.01)
        assert np.allclose(slow.waypoints[-1], fast.waypoints[-1])
        assert len(slow) > 3 * (len(fast) - 1)
        steps = np.linalg.norm(np.diff(fast.waypoints, axis=0), axis=1)
        # smooth: starts and ends at rest, peak step near 1.875 x mean speed x dt
        assert steps[0] < 0.05 * steps.max() and steps[-1] < 0.05 * steps.max()
        assert steps.max() <= 1.5 * 1.875 * 4.0 * 0.01

    def test_info_is_json(self):
        info = bezier(np.random.default_rng(0), START).info()
        assert json.loads(json.dumps(info))["kind"] == "bezier"

    def test_exception(self):
        rng = np.random.default_rng(0)
        with pytest.raises(TypeError, match="numpy.random.Generator"):
            bezier(0, START)
        with pytest.raises(ValueError, match=r"start must be a finite \(3,\) position"):
            bezier(rng, [0.0, 0.0])
        with pytest.raises(ValueError, match="distance must satisfy"):
            bezier(rng, START, distance=(2.0, 1.0))
        with pytest.raises(ValueError, match="middle must lie within"):
            bezier(rng, START, middle=(0.5, 1.5))
        with pytest.raises(ValueError, match="scale must be a positive number"):
            bezier(rng, START, scale=0.0)
        with pytest.raises(ValueError, match=r"targets must have shape \(N, 3\)"):
            bezier(rng, START, targets=np.zeros((4, 2)))


class TestRandomSteps:
    @pytest.mark.parametrize("scale", [1.0, 0.25])
    def test_bounded_steps(self, scale):
        for seed in range(20):
            traj = random_steps(np.random.default_rng(seed), START * scale, scale=scale, n_steps=4)
            wp, knots = traj.waypoints, np.array(traj.params["knots"])
            assert traj.kind == "random" and knots.shape == (5, 3)
            assert np.array_equal(wp[0], START * scale) and np.allclose(wp[-1], knots[-1])
            step = np.linalg.norm(np.diff(knots[:, :2], axis=0), axis=1)
            assert np.all(step >= 0.3 * scale - 1e-12) and np.all(step <= 1.0 * scale + 1e-12)
            # every waypoint lies on a segment between knots: inside the walk's reach and height band
            assert np.linalg.norm(wp[:, :2] - wp[0, :2], axis=1).max() <= 4 * 1.0 * scale + 1e-9
            assert wp[:, 2].min() >= START[2] * scale - 1e-12
            assert wp[:, 2].max() <= START[2] * scale + 0.3 * scale + 1e-12
            assert 0.1 * scale <= traj.lift <= 0.3 * scale
            assert knots[-1, 2] == pytest.approx(START[2] * scale)
            assert traj.distance <= 4 * 1.0 * scale + 1e-12

    def test_pauses_at_knots(self):
        traj = random_steps(np.random.default_rng(5), START, n_steps=3)
        knots = np.array(traj.params["knots"])
        for k in knots:
            assert np.linalg.norm(traj.waypoints - k, axis=1).min() < 1e-12

    def test_floor(self):
        traj = random_steps(np.random.default_rng(5), START, n_steps=3, floor=lambda xy: 0.4)
        assert np.all(np.array(traj.params["knots"])[1:, 2] >= 0.4)

    def test_exception(self):
        rng = np.random.default_rng(0)
        with pytest.raises(ValueError, match="n_steps must be an integer >= 1"):
            random_steps(rng, START, n_steps=0)
        with pytest.raises(ValueError, match=r"turn must lie in \[0, pi\]"):
            random_steps(rng, START, turn=4.0)
        with pytest.raises(TypeError, match=r"step must be a \(min, max\) pair"):
            random_steps(rng, START, step=1.0)
