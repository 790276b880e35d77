"""Cloth families: specs, draws, grid relabellings, and family splits (deterministic, resumable,
self-describing)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from click.testing import CliRunner

import sft
from sft.data import load_split
from sft.data.generate import generate_split, parse_preset_mix
from sft.errors import InputError
from sft.family import ClothFamily, ClothSpec, grid_relabellings, grid_rest
from sft.render.cameras import CAMERA_SAMPLINGS, CameraSampling, sample_camera
from sft.sim import PRESETS

# A small family so that a split takes seconds: few vertices, small images.
SMALL = ClothFamily(shorter_verts=(5, 6), aspect=(1.0, 2.0), exclude_aspect=((1.3, 1.5),))
SPLIT = dict(count=4, image_size=(32, 32), progress=False, workers=1, family=SMALL, camera_sampling=CAMERA_SAMPLINGS["varied"])


class TestClothSpec:
    def test_template_matches_the_grid(self):
        spec = ClothSpec(width=0.3, height=0.5, nx=4, ny=6, texture="patterned", texture_seed=3)
        t = spec.template()
        assert t.grid_shape == (6, 4) and t.num_verts == 24
        assert t.size == pytest.approx((0.3, 0.5))
        assert np.array_equal(grid_rest(spec), t.verts.numpy())
        # texture resolution follows the shorter side, not the physical size
        assert t.texture.shape[1] == 512

    def test_array_and_dict_round_trip(self):
        spec = ClothSpec(width=1.25, height=2.5, nx=5, ny=9, texture="plain", texture_seed=11)
        assert ClothSpec.from_array(spec.to_array()) == spec
        assert ClothSpec.from_dict(spec.to_dict()) == spec

    def test_plain_colour_follows_the_seed(self):
        a = ClothSpec(1, 1, 3, 3, texture="plain", texture_seed=1).template().texture
        b = ClothSpec(1, 1, 3, 3, texture="plain", texture_seed=2).template().texture
        assert len(torch.unique(a.reshape(-1, 3), dim=0)) == 1
        assert not torch.equal(a, b)

    @pytest.mark.parametrize("bad", [dict(width=0), dict(nx=1), dict(texture="velvet"), dict(texture_seed=-1)])
    def test_bad_values(self, bad):
        with pytest.raises(InputError):
            ClothSpec(**bad)

    def test_bad_row(self):
        with pytest.raises(InputError, match="6 numbers"):
            ClothSpec.from_array(np.zeros(5))
        with pytest.raises(InputError, match="texture code"):
            ClothSpec.from_array(np.array([1, 1, 3, 3, 9, 0]))


class TestClothFamily:
    def test_draws_cover_the_family_and_skip_the_excluded_aspects(self):
        fam = ClothFamily()
        rng = np.random.default_rng(0)
        specs = [fam.draw(rng) for _ in range(400)]
        aspects = np.array([s.aspect for s in specs])
        assert aspects.min() >= 1.0 - 1e-9 and aspects.max() <= 2.5 + 1e-9
        inside = ((aspects > 1.2 + 1e-6) & (aspects < 1.4 - 1e-6)) | ((aspects > 2.1 + 1e-6) & (aspects < 2.3 - 1e-6))
        assert not inside.any()
        for s in specs:  # equal spacing both ways
            assert s.width / (s.nx - 1) == pytest.approx(s.height / (s.ny - 1))
            assert s.num_verts <= fam.max_verts
        assert {s.texture for s in specs} == {"textured", "plain", "patterned"}
        sides = np.array([s.shorter_side for s in specs])
        assert sides.min() >= 0.3 - 1e-9 and sides.max() <= 4.0 + 1e-9

    def test_fixed_aspects(self):
        fam = ClothFamily(aspects=(1.3, 2.2), shorter_verts=(21,))
        rng = np.random.default_rng(1)
        assert {round(fam.draw(rng).aspect, 6) for _ in range(40)} == {1.3, 2.2}
        assert fam.covers_aspect(1.3) and not fam.covers_aspect(1.5)

    def test_same_rng_same_cloth(self):
        a = [ClothFamily().draw(np.random.default_rng(5)) for _ in range(2)]
        assert a[0] == a[1]

    def test_round_trip(self):
        fam = ClothFamily(exclude_aspect=((1.1, 1.2),), landscape=0.5)
        assert ClothFamily.from_dict(fam.to_dict()) == fam

    @pytest.mark.parametrize("bad", [dict(aspect=(0.5, 2.0)), dict(exclude_aspect=((1.0, 2.5),)), dict(shorter_side=(0, 1)),
                                     dict(textures=("velvet",), texture_weights=(1.0,)), dict(texture_weights=(0.5, 0.5, 0.5)),
                                     dict(shorter_verts=()), dict(aspects=(0.7,))])
    def test_bad_values(self, bad):
        with pytest.raises(InputError):
            ClothFamily(**bad)


class TestGridRelabellings:
    @pytest.mark.parametrize("ny,nx,count", [(6, 4, 4), (5, 5, 8), (2, 3, 4)])
    def test_maps_the_rest_grid_onto_itself(self, ny, nx, count):
        spec = ClothSpec(width=1.0 * (nx - 1), height=1.0 * (ny - 1), nx=nx, ny=ny)
        rest = grid_rest(spec).astype(np.float64)
        perms = grid_relabellings(ny, nx)
        assert perms.shape == (count, ny * nx) and np.array_equal(perms[0], np.arange(ny * nx))
        seen = set()
        for p in perms:
            assert sorted(p.tolist()) == list(range(ny * nx))  # a permutation
            # rest[p] is a rigid image of rest: an orthogonal 2-D map about the centre
            a, *_ = np.linalg.lstsq(rest[:, :2], rest[p][:, :2], rcond=None)
            assert np.allclose(rest[:, :2] @ a, rest[p][:, :2], atol=1e-9)
            assert np.allclose(a.T @ a, np.eye(2), atol=1e-9)
            seen.add(p.tobytes())
        assert len(seen) == count  # all distinct

    def test_agrees_with_the_template_group_of_a_plain_cloth(self):
        t = ClothSpec(1.0, 1.0, 5, 5, texture="plain").template()
        mine = {p.tobytes() for p in grid_relabellings(5, 5)}
        theirs = {p.numpy().astype(np.int64).tobytes() for p in t.symmetries()}
        assert mine == theirs

    def test_a_non_square_grid_is_not_square(self):
        with pytest.raises(InputError):
            grid_relabellings(3, 4, square=True)


class TestCameras:
    def test_fixed_sampling_records_what_it_always_did(self):
        assert CameraSampling().to_dict() == {"distance": 10.0, "elevation_deg": 55.0, "azimuth_deg": 0.0, "fov_deg": 50.0,
                                              "target_jitter": 0.15, "eye_jitter": 0.2, "angle_jitter_deg": 4.0,
                                              "roll_jitter_deg": 3.0}

    def test_ranged_cameras_see_the_whole_cloth_from_above(self):
        verts = sft.Template.grid(0.3, 0.6, 5, 9).verts.numpy().astype(np.float64)
        rng = np.random.default_rng(0)
        for name in ("varied", "top-down"):
            for _ in range(10):
                cam = sample_camera(rng, verts, shorter_side=0.3, width=64, height=48, sampling=CAMERA_SAMPLINGS[name])
                pts = torch.from_numpy(verts).float()[None]
                pix = cam.project(pts)
                assert (cam.world_to_camera_points(pts)[..., 2] > 0).all()
                assert (pix[..., 0] >= 0).all() and (pix[..., 0] <= 63).all() and (pix[..., 1] >= 0).all() and (pix[..., 1] <= 47).all()
                if name == "top-down":  # the optical axis points (almost) straight down
                    axis = cam.world_to_camera[0, 2, :3]
                    assert float(axis[2]) < -0.99

    def test_bad_range(self):
        with pytest.raises(InputError):
            CameraSampling(fov_range_deg=(50, 10))


@pytest.fixture(scope="module")
def split(tmp_path_factory):
    out = tmp_path_factory.mktemp("fam")
    meta = generate_split(out, split="train", seed=3, preset="paper:0.5,folds:0.5", **SPLIT)
    return out, meta


class TestFamilySplit:
    def test_self_describing(self, split):
        out, meta = split
        data = load_split(out / "train")
        assert data.is_family and meta["family"] == SMALL.to_dict() and meta["preset"] == {"folds": 0.5, "paper": 0.5}
        for i in range(4):
            spec = data.cloth(i)
            template = data.template_at(i)
            assert template.num_verts == spec.num_verts == data.verts(i).shape[0]
            assert np.all(np.asarray(data[i]["verts"])[spec.num_verts:] == 0)
            obs = data.observation(i)
            assert obs.depth_scale == pytest.approx(4000.0 / spec.shorter_side)
            # the stored truth renders to the stored mask
            from sft.render import render_template

            r = render_template(template, obs.camera, data.verts(i))
            agree = (r.mask[0, 0] == obs.mask[0]).float().mean()
            assert agree > 0.99
            assert int(data[i]["preset"]) in (0, 1)

    def test_deterministic_and_resumable(self, split, tmp_path):
        out, _ = split
        generate_split(tmp_path, split="train", seed=3, preset="paper:0.5,folds:0.5", limit=2, **SPLIT)
        generate_split(tmp_path, split="train", seed=3, preset="paper:0.5,folds:0.5", **SPLIT)
        a, b = load_split(out / "train"), load_split(tmp_path / "train")
        for name in ("rgb", "depth", "verts", "cloth", "num_verts", "preset", "world_to_camera"):
            assert np.asarray(a.field(name)).tobytes() == np.asarray(b.field(name)).tobytes(), name

    def test_other_settings_refused(self, split):
        out, _ = split
        with pytest.raises(InputError, match="other settings"):
            generate_split(out, split="train", seed=3, preset="paper", **SPLIT)

    def test_dataset_items_pad_to_the_family(self, split):
        from sft.data import ClothDataset

        out, _ = split
        ds = ClothDataset(out / "train")
        item = ds[0]
        assert item["verts"].shape == (SMALL.max_verts, 3) and item["cloth"].shape == (6,)
        assert int(item["num_verts"]) == load_split(out / "train").cloth(0).num_verts


def test_preset_mix_parsing():
    assert parse_preset_mix("paper", PRESETS) == "paper"
    assert parse_preset_mix("paper:1,folds:3", PRESETS) == {"folds": 0.75, "paper": 0.25}
    assert parse_preset_mix({"paper": 1.0, "folds": 0.0}, PRESETS) == "paper"
    for bad in ("velvet", "paper:x", "paper:1,velvet:1", {"paper": -1.0, "folds": 2.0}):
        with pytest.raises(InputError):
            parse_preset_mix(bad, PRESETS)


def test_cli_generate_family(tmp_path):
    from sft_cli.main import cli

    res = CliRunner().invoke(cli, ["generate", "--out", str(tmp_path), "--count", "1", "--family", "--cameras", "varied",
                                   "--image-size", "32", "--workers", "1"])
    assert res.exit_code == 0, res.output
    assert load_split(tmp_path / "train").is_family
    res = CliRunner().invoke(cli, ["generate", "--out", str(tmp_path / "b"), "--count", "1", "--family",
                                   str(tmp_path / "missing.json")])
    assert res.exit_code == 2 and "missing.json" in res.output
