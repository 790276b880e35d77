from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import sft
from sft.classical.matching import MatchSettings, texture_matches, uv_to_surface


@pytest.fixture(scope="module")
def textured():
    return sft.Template.grid(2.0, 3.0, 9, 13, texture_px_per_unit=128)


@pytest.fixture(scope="module")
def camera():
    return sft.Camera.look_at(eye=(0.0, 0.0, 5.0), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), width=160, height=160, fov_deg=45.0)


def _inside(p, tri):
    """Slow reference: barycentrics of p in tri (3, 2), or None when outside."""
    m = np.stack([tri[1] - tri[0], tri[2] - tri[0]], 1)
    l1, l2 = np.linalg.solve(m, p - tri[0])
    b = np.array([1 - l1 - l2, l1, l2])
    return b if (b >= -1e-9).all() else None


def test_uv_to_surface_against_brute_force(textured):
    rng = np.random.default_rng(0)
    uv = rng.uniform(0.01, 0.99, size=(200, 2))
    face, bary = uv_to_surface(textured, uv)
    tri_uv = textured.uvs.double().numpy()[textured.faces.numpy()]
    assert (face >= 0).all()
    np.testing.assert_allclose(np.einsum("nk,nkd->nd", bary, tri_uv[face]), uv, atol=1e-9)
    for p, f in zip(uv[:40], face[:40]):
        assert f in [k for k in range(len(tri_uv)) if _inside(p, tri_uv[k]) is not None]


def test_uv_outside_every_face(textured):
    half = sft.Template(textured.verts, textured.faces[: len(textured.faces) // 2], textured.uvs, textured.texture)
    centroids = textured.uvs.double().numpy()[textured.faces.numpy()].mean(1)
    kept, removed = centroids[: len(half.faces)], centroids[len(half.faces):]
    face, _ = uv_to_surface(half, np.concatenate([kept[:5], removed[-5:]]))
    np.testing.assert_array_equal(face, [0, 1, 2, 3, 4, -1, -1, -1, -1, -1])


def _reprojection(matches, template, verts, camera):
    p = matches.surface_points(verts, template.faces)
    px = camera.to(dtype=torch.float64).project(torch.from_numpy(p)[None])[0].numpy()
    return np.linalg.norm(px - matches.pixels, axis=1)


def test_matches_on_a_textured_render(textured, camera, observe):
    truth = textured.verts.clone()
    truth[:, 2] = 0.2 * torch.sin(1.5 * truth[:, 0]) + 0.2
    obs = observe(textured, truth, camera)
    m = texture_matches(obs, textured)
    assert len(m) >= 15, m.counts
    err = _reprojection(m, textured, truth, camera)
    assert np.mean(err < 1.5) > 0.9
    assert m.has_depth.all()
    assert m.mirrored[err < 1.5].mean() < 0.1  # the front shows the texture as it is


def test_matches_on_the_mirrored_back(textured, camera, observe):
    a = math.pi  # turned face down about the y axis: the camera sees the back, mirrored
    rot = torch.tensor([[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0], [-math.sin(a), 0.0, math.cos(a)]])
    truth = textured.verts @ rot.T + torch.tensor([0.0, 0.0, 0.1])
    obs = observe(textured, truth, camera)
    m = texture_matches(obs, textured)
    good = _reprojection(m, textured, truth, camera) < 1.5
    assert good.sum() >= 15 and m.mirrored[good].mean() > 0.9, m.counts
    assert good.sum() > len(texture_matches(obs, textured, mirrored=False))


def test_plain_texture_has_no_matches(camera, observe):
    plain = sft.Template.grid(2.0, 3.0, 9, 13, texture="plain", texture_px_per_unit=64)
    m = texture_matches(observe(plain, plain.verts, camera), plain)
    assert len(m) == 0 and m.counts["texture_keypoints"] == 0


def test_bad_input(textured, camera, observe):
    with pytest.raises(TypeError, match="sft.Observation"):
        texture_matches("obs", textured)
    obs = observe(textured, textured.verts, camera)
    with pytest.raises(ValueError, match="descriptor must be one of"):
        texture_matches(obs, textured, descriptor="rgb")
    with pytest.raises(ValueError, match=r"upscale must be an integer >= 1, got 0"):
        texture_matches(obs, textured, upscale=0)
    with pytest.raises(ValueError, match=r"unknown setting\(s\) upscael for MatchSettings; valid: .*\bupscale\b"):
        texture_matches(obs, textured, upscael=2)
    with pytest.raises(ValueError, match="a MatchSettings or options, not both"):
        texture_matches(obs, textured, MatchSettings(), upscale=2)
    for bad, match in [({"ratio": 0.0}, r"ratio must lie in \(0.0, 1.0\]"), ({"texture_scales": ()}, "one or more positive"),
                       ({"mirrored": 1}, "true or false"), ({"affine_tolerance_px": 0}, "positive number")]:
        with pytest.raises(ValueError, match=match):
            MatchSettings(**bad)


def test_settings_and_options_agree(textured, camera, observe):
    """The same matches from a MatchSettings and from its fields given as options; the settings
    round-trip through JSON."""
    obs = observe(textured, textured.verts, camera)
    s = MatchSettings(upscale=2, mirrored=False)
    assert MatchSettings.from_dict(s.to_dict()) == s
    a, b = texture_matches(obs, textured, s), texture_matches(obs, textured, upscale=2, mirrored=False)
    np.testing.assert_array_equal(a.pixels, b.pixels)
    assert len(a) > 0 and a.counts == b.counts


def test_opponent_channels_against_the_formula():
    from sft.classical.matching import _opponent

    rgb = np.array([[[0, 0, 0], [255, 255, 255], [255, 0, 0], [0, 255, 0], [0, 0, 255], [10, 200, 90]]], np.uint8)
    o1, o2, o3 = (c[0].astype(float) for c in _opponent(rgb))
    r, g, b = (rgb[0, :, k].astype(float) for k in range(3))
    np.testing.assert_allclose(o1, np.round((r - g + 255) / 2), atol=0.5)
    np.testing.assert_allclose(o2, np.round((r + g - 2 * b + 510) / 4), atol=0.5)
    np.testing.assert_allclose(o3, np.round((r + g + b) / 3), atol=0.5)
    # A grey image has no colour: the two colour channels sit at their middle.
    grey = np.repeat(np.arange(0, 256, 51, dtype=np.uint8)[None, :, None], 3, axis=2)
    o1, o2, o3 = _opponent(grey)
    assert (np.abs(o1.astype(int) - 128) <= 1).all() and (np.abs(o2.astype(int) - 128) <= 1).all()
    np.testing.assert_array_equal(o3, grey[..., 0])


def _same_grey_halves(h: int, w: int, seed: int = 0) -> np.ndarray:
    """A texture whose left and right halves have the same grey image but independent colours."""
    import cv2

    rng = np.random.default_rng(seed)
    blobs = lambda: cv2.GaussianBlur(rng.uniform(-1, 1, (h, w // 2)).astype(np.float32), (0, 0), 3.0)  # noqa: E731
    norm = lambda x: x / np.abs(x).max()  # noqa: E731
    y = 128 + 70 * norm(blobs())
    halves = []
    for _ in range(2):
        ycrcb = np.stack([y, 128 + 40 * norm(blobs()), 128 + 40 * norm(blobs())], -1)
        halves.append(cv2.cvtColor(np.clip(np.round(ycrcb), 0, 255).astype(np.uint8), cv2.COLOR_YCrCb2RGB))
    return np.ascontiguousarray(np.concatenate(halves, 1))


def test_colour_descriptors_tell_apart_what_grey_cannot(camera, observe):
    import cv2

    template = sft.Template.grid(2.0, 3.0, 9, 13, texture_px_per_unit=128)
    template = template.with_texture(_same_grey_halves(*template.texture.shape[:2]))
    left, right = np.split(template.texture.numpy(), 2, axis=1)
    grey_gap = np.abs(cv2.cvtColor(left, cv2.COLOR_RGB2GRAY).astype(int) - cv2.cvtColor(right, cv2.COLOR_RGB2GRAY)).mean()
    assert grey_gap < 2.0  # the premise: the halves look the same in grey
    truth = template.verts.clone()
    truth[:, 2] = 0.15 * torch.sin(1.5 * truth[:, 1]) + 0.2
    obs = observe(template, truth, camera)
    colour = texture_matches(obs, template)  # opponent colours, the default
    grey = texture_matches(obs, template, descriptor="gray")
    good = _reprojection(colour, template, truth, camera) < 1.5
    assert good.sum() >= 15 and good.mean() > 0.9, colour.counts
    # Each grey feature has a twin in the other half, so the ratio test rejects nearly all of them.
    assert len(grey) < 0.5 * good.sum(), (grey.counts, colour.counts)


def test_texture_features_are_reused_and_bounded(textured, camera, observe, monkeypatch):
    from sft.classical import matching

    obs = observe(textured, textured.verts, camera)
    monkeypatch.setattr(matching, "_TEXTURE_FEATURES", type(matching._TEXTURE_FEATURES)())
    first = texture_matches(obs, textured)
    cached = dict(matching._TEXTURE_FEATURES)
    assert len(cached) == 6  # 3 scales x (front, mirrored), none of them at 1.0 twice
    again = texture_matches(obs, textured)
    assert all(matching._TEXTURE_FEATURES[k] is v for k, v in cached.items())  # taken, not recomputed
    for a, b in ((first.pixels, again.pixels), (first.faces, again.faces), (first.bary, again.bary)):
        np.testing.assert_array_equal(a, b)
    # Another texture, same scales: its own entries; the oldest go once the cache is full.
    monkeypatch.setattr(matching, "_MAX_TEXTURE_FEATURES", 8)
    other = textured.with_texture("textured", seed=1)
    texture_matches(observe(other, other.verts, camera), other)
    assert len(matching._TEXTURE_FEATURES) == 8
    assert sum(k in matching._TEXTURE_FEATURES for k in cached) == 2


def test_texture_features_are_cached_on_disk(textured, camera, observe, monkeypatch, tmp_path):
    """A new process (here: an empty memory cache) reads the features from disk instead of running
    SIFT again, and gets the same matches; a torn file is computed again; an unwritable folder, or
    ``SFT_CACHE=""``, only costs the time."""
    from sft.classical import matching

    monkeypatch.setenv("SFT_CACHE", str(tmp_path / "cache"))
    obs = observe(textured, textured.verts, camera)
    monkeypatch.setattr(matching, "_TEXTURE_FEATURES", type(matching._TEXTURE_FEATURES)())
    first = texture_matches(obs, textured)
    files = sorted((tmp_path / "cache" / "texture-features").glob("*.npz"))
    assert len(files) == 6
    computed = []
    real = matching._compute_features
    monkeypatch.setattr(matching, "_compute_features", lambda *a: computed.append(1) or real(*a))
    monkeypatch.setattr(matching, "_TEXTURE_FEATURES", type(matching._TEXTURE_FEATURES)())
    again = texture_matches(obs, textured)
    assert computed == []  # all six read from disk
    for a, b in ((first.pixels, again.pixels), (first.faces, again.faces), (first.bary, again.bary)):
        np.testing.assert_array_equal(a, b)
    files[0].write_bytes(b"not an npz")
    monkeypatch.setattr(matching, "_TEXTURE_FEATURES", type(matching._TEXTURE_FEATURES)())
    texture_matches(obs, textured)
    assert computed == [1] and matching._read_features(files[0]) is not None  # recomputed and rewritten
    blocked = tmp_path / "blocked"
    blocked.write_text("a file where the cache folder should be")
    for root in (str(blocked), ""):
        monkeypatch.setenv("SFT_CACHE", root)
        monkeypatch.setattr(matching, "_TEXTURE_FEATURES", type(matching._TEXTURE_FEATURES)())
        np.testing.assert_array_equal(texture_matches(obs, textured).pixels, first.pixels)
    assert sft.io.cache_dir("x") is None


def _ratio_matches_reference(d_img, d_tex, uv_tex, ratio, distinct_uv):
    """Slow reference: OpenCV's brute-force k-NN both ways, then the ratio test row by row."""
    import cv2

    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(d_img, d_tex, k=min(8, len(d_tex)))
    back = {m[0].queryIdx: m[0].trainIdx for m in cv2.BFMatcher(cv2.NORM_L2).knnMatch(d_tex, d_img, k=1) if m}
    kept = []
    for row in knn:
        best = row[0]
        second = next((m for m in row[1:] if np.linalg.norm(uv_tex[m.trainIdx] - uv_tex[best.trainIdx]) > distinct_uv), None)
        if back.get(best.trainIdx) == best.queryIdx and (second is None or best.distance < ratio * second.distance):
            kept.append((best.queryIdx, best.trainIdx, best.distance))
    return kept


@pytest.mark.parametrize("texture_count", [3, 300])
def test_ratio_matches_against_brute_force(texture_count):
    """One distance matrix gives what OpenCV's brute-force matcher and the row-by-row ratio test
    give: the mutual check, the ratio test, a second best that lies elsewhere in UV (duplicates of a
    feature close in UV do not veto it), and fewer than 8 texture features."""
    from sft.classical.matching import _ratio_matches

    rng = np.random.default_rng(3)

    def unit(x):
        return (x / np.linalg.norm(x, axis=-1, keepdims=True)).reshape(len(x), -1).astype(np.float32)

    d_tex = unit(rng.random((texture_count, 3, 128)))
    uv = rng.random((texture_count, 2))
    # The first (up to) ten texture features again, slightly changed and a hair away in UV (one feature
    # found at two scales), so that the second best must be looked for further down the list.
    dup = min(10, texture_count)
    d_tex = np.concatenate([d_tex, unit(d_tex[:dup].reshape(-1, 3, 128) + 0.01 * rng.random((dup, 3, 128)))])
    uv = np.concatenate([uv, uv[:dup] + 0.001])
    # Image descriptors: noisy copies of some texture features (clear matches), ambiguous mixtures of
    # two, and unrelated ones.
    picks = rng.choice(len(d_tex), 40)
    d_img = np.concatenate([
        unit(d_tex[picks].reshape(-1, 3, 128) + 0.05 * rng.random((40, 3, 128))),
        unit(d_tex[picks[:20]].reshape(-1, 3, 128) + rng.uniform(0.5, 1.5, (20, 1, 1)) * d_tex[picks[20:]].reshape(-1, 3, 128)),
        unit(rng.random((30, 3, 128))),
    ])
    qi, ti, dist = _ratio_matches(d_img, d_tex, uv, 0.8, 0.03)
    expected = _ratio_matches_reference(d_img, d_tex, uv, 0.8, 0.03)
    assert 0 < len(expected) < len(d_img)  # the case holds matches, and rejected ones
    assert [(int(q), int(t)) for q, t in zip(qi, ti)] == [(q, t) for q, t, _ in expected]
    np.testing.assert_allclose(dist, [d for _, _, d in expected], rtol=1e-4)
    empty = _ratio_matches(d_img[:0], d_tex, uv, 0.8, 0.03)
    assert all(len(x) == 0 for x in empty)


@pytest.mark.parametrize("k", [1, 2, 8, 40])
def test_nearest_against_full_sort(k):
    """Each row's k smallest entries, by column index, as a full sort of the row gives them (a
    (N, M) matrix with distinct entries; k >= M returns every column)."""
    from sft.classical.matching import _nearest

    rng = np.random.default_rng(k)
    d2 = rng.permutation(30 * 25).reshape(30, 25).astype(np.float32)
    got = _nearest(d2, k)
    want = np.sort(np.argsort(d2, axis=1, kind="stable")[:, :k], axis=1)
    assert got.shape == (30, min(k, 25)) and got.dtype.kind == "i"
    np.testing.assert_array_equal(got, want)
    # the transposed view, as the mutual check passes it
    np.testing.assert_array_equal(_nearest(d2.T, 2), np.sort(np.argsort(d2.T, axis=1)[:, :2], axis=1))
