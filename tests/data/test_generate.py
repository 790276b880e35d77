from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner

import sft
from sft.data import ClothDataset, export_sample, generate_split, load_split, parse_shard
from sft.data import generate as generate_module
from sft.data.storage import DATA_FIELDS
from sft.errors import InputError
from sft_cli.main import cli

TINY = dict(count=4, image_size=(32, 32), progress=False)


@pytest.fixture(scope="module")
def reference(tmp_path_factory, tiny_template):
    out = tmp_path_factory.mktemp("ref")
    meta = generate_split(out, split="test", template=tiny_template, workers=1, seed=7, **TINY)
    return out, meta


def _data(folder):
    split = load_split(folder)
    return {name: np.asarray(split.field(name)) for name in DATA_FIELDS}


def _assert_same(a, b):
    for name in DATA_FIELDS:
        assert a[name].tobytes() == b[name].tobytes(), name


class TestGenerate:
    def test_layout_and_meta(self, reference, tiny_template):
        out, meta = reference
        split = load_split(out / "test")
        assert len(split) == 4
        s = split[0]
        assert s["rgb"].shape == (32, 32, 3) and s["rgb"].dtype == np.uint8
        assert s["depth"].dtype == np.uint16 and s["normals"].dtype == np.int8 and s["mask"].dtype == bool
        assert s["verts"].shape == (48, 3) and s["verts"].dtype == np.float32
        assert meta["complete"] and meta["count"] == 4 and meta["seed"] == 7 and meta["split"] == "test"
        assert {"mujoco", "open3d", "torch"} <= set(meta["versions"])
        q = meta["quality"]
        assert q["samples"] == 4 and {"max_edge_stretch", "min_z", "fraction_self_intersecting", "fraction_folded",
                                        "mean_displacement", "seconds_per_sample"} <= set(q)
        # every sample shows the cloth, and the stored truth renders to the stored mask
        for i in range(4):
            assert split[i]["mask"].sum() > 20
        obs = split.observation(2)
        from sft.render import render_template

        again = render_template(split.template, obs.camera, split.verts(2))
        assert torch.equal(again.mask[0], obs.mask)
        assert float((again.depth[0] - obs.depth).abs().max()) <= 0.5 / meta["depth_scale"] + 1e-5

    def test_determinism_across_workers(self, reference, tmp_path, tiny_template):
        out, _ = reference
        generate_split(tmp_path, split="test", template=tiny_template, workers=2, seed=7, **TINY)
        _assert_same(_data(out / "test"), _data(tmp_path / "test"))

    def test_seed_and_split_change_the_data(self, reference, tmp_path, tiny_template):
        out, _ = reference
        generate_split(tmp_path, split="val", template=tiny_template, workers=1, seed=7, **TINY)
        assert not np.array_equal(_data(out / "test")["verts"], _data(tmp_path / "val")["verts"])

    def test_resume_after_interrupt(self, reference, tmp_path, tiny_template, monkeypatch):
        out, _ = reference
        real = generate_module._SampleMaker.__call__
        calls = {"n": 0}

        def flaky(self, index):
            calls["n"] += 1
            if calls["n"] == 3:
                raise KeyboardInterrupt
            return real(self, index)

        monkeypatch.setattr(generate_module._SampleMaker, "__call__", flaky)
        with pytest.raises(KeyboardInterrupt, match="2/4 samples on disk"):
            generate_split(tmp_path, split="test", template=tiny_template, workers=1, seed=7, **TINY)
        partial = load_split(tmp_path / "test", allow_incomplete=True)
        assert int(np.asarray(partial.field("done")).sum()) == 2
        assert not json.loads((tmp_path / "test" / "meta.json").read_text())["complete"]
        with pytest.raises(InputError, match="2 samples are not made yet"):
            load_split(tmp_path / "test")
        monkeypatch.setattr(generate_module._SampleMaker, "__call__", real)
        made = []
        monkeypatch.setattr(generate_module._SampleMaker, "__call__", lambda self, i: (made.append(i), real(self, i))[1])
        generate_split(tmp_path, split="test", template=tiny_template, workers=1, seed=7, **TINY)
        assert sorted(made) == [2, 3]  # only the missing samples are made again
        _assert_same(_data(out / "test"), _data(tmp_path / "test"))

    def test_limit_then_rest(self, reference, tmp_path, tiny_template):
        out, _ = reference
        meta = generate_split(tmp_path, split="test", template=tiny_template, workers=1, seed=7, limit=2, **TINY)
        assert not meta["complete"] and meta["quality"]["samples"] == 2
        done = np.asarray(load_split(tmp_path / "test", allow_incomplete=True).field("done"))
        assert done.tolist() == [1, 1, 0, 0]
        generate_split(tmp_path, split="test", template=tiny_template, workers=1, seed=7, **TINY)
        _assert_same(_data(out / "test"), _data(tmp_path / "test"))

    def test_shards_stitch(self, reference, tmp_path, tiny_template):
        out, _ = reference
        for k in range(3):
            generate_split(tmp_path, split="test", template=tiny_template, workers=1, seed=7, shard=(k, 3), **TINY)
        assert sorted(p.name for p in (tmp_path / "test").iterdir()) == ["shard-0-of-3", "shard-1-of-3", "shard-2-of-3"]
        _assert_same(_data(out / "test"), _data(tmp_path / "test"))

    def test_missing_shard(self, tmp_path, tiny_template):
        generate_split(tmp_path, split="test", template=tiny_template, workers=1, seed=7, shard=(0, 2), **TINY)
        with pytest.raises(InputError, match=r"expected \[2\] shards, found shards \[0\]"):
            load_split(tmp_path / "test")

    def test_dataset_and_export(self, reference, tmp_path):
        out, meta = reference
        ds = ClothDataset(out / "test")
        item = ds[1]
        assert item["rgb"].shape == (3, 32, 32) and item["depth"].shape == (1, 32, 32) and item["verts"].shape == (48, 3)
        on = item["mask"][0]
        assert torch.allclose(item["normals"].norm(dim=0)[on], torch.tensor(1.0), atol=1e-5)
        loader = torch.utils.data.DataLoader(ds, batch_size=2)
        assert next(iter(loader))["rgb"].shape == (2, 3, 32, 32)
        export_sample(out / "test", 1, tmp_path / "s1")
        obs = sft.Observation.load(tmp_path / "s1")
        gt = sft.Template.load(tmp_path / "s1" / "gt_mesh.obj")
        assert torch.allclose(gt.verts, item["verts"], atol=1e-6)
        assert torch.allclose(obs.depth, item["depth"], atol=1e-3)
        with pytest.raises(InputError, match="already holds an observation"):
            export_sample(out / "test", 1, tmp_path / "s1")
        with pytest.raises(InputError, match="sample 9 out of range"):
            export_sample(out / "test", 9, tmp_path / "s9")


class TestBadInput:
    @pytest.mark.parametrize("kwargs, match", [
        (dict(preset="wild"), "preset must be one of"),
        (dict(texture="stripes"), "texture must be one of"),
        (dict(count=0), "count must be a positive integer"),
        (dict(split="dev"), "split must be one of"),
        (dict(workers=0), "workers must be >= 1"),
    ])
    def test_exception(self, tmp_path, tiny_template, kwargs, match):
        args = {**dict(split="train", template=tiny_template, count=2, image_size=(32, 32), progress=False), **kwargs}
        with pytest.raises(ValueError, match=match):
            generate_split(tmp_path, **args)
        assert not any(tmp_path.iterdir())  # nothing written

    def test_other_settings_refused(self, reference, tiny_template):
        out, _ = reference
        before = (out / "test" / "verts.npy").read_bytes()
        with pytest.raises(InputError, match="holds a dataset made with other settings.*seed: 7 there, 8 now"):
            generate_split(out, split="test", template=tiny_template, workers=1, seed=8, **TINY)
        assert (out / "test" / "verts.npy").read_bytes() == before

    def test_other_simulator_refused(self, tmp_path, tiny_template, monkeypatch):
        """A split begun with another MuJoCo is not finished with this one (its new samples would
        not match the others); a complete one is left as it is."""
        generate_split(tmp_path, split="test", template=tiny_template, workers=1, seed=7, limit=2, **TINY)
        before = (tmp_path / "test" / "verts.npy").read_bytes()
        monkeypatch.setattr(generate_module, "_mujoco_version", lambda: "0.0.1")
        with pytest.raises(InputError, match=r"made with MuJoCo \d.*this is MuJoCo 0\.0\.1.*the 2 samples still to make"):
            generate_split(tmp_path, split="test", template=tiny_template, workers=1, seed=7, **TINY)
        assert (tmp_path / "test" / "verts.npy").read_bytes() == before
        meta = generate_split(tmp_path, split="test", template=tiny_template, workers=1, seed=7, limit=2, **TINY)
        assert meta["quality"]["samples"] == 2  # nothing left to make below the limit: no refusal

    def test_non_grid_template(self, tmp_path, tiny_template):
        odd = sft.Template(tiny_template.verts, tiny_template.faces, tiny_template.uvs, tiny_template.texture, grid_shape=None)
        with pytest.raises(ValueError, match="not a regular grid"):
            generate_split(tmp_path, template=odd, count=1, progress=False)

    def test_parse_shard(self):
        assert parse_shard("1/4") == (1, 4) and parse_shard(None) is None
        for bad in ("4/4", "a/b", "1", "-1/3"):
            with pytest.raises(ValueError, match="shard"):
                parse_shard(bad)

    def test_cli_happy_path(self, tmp_path, tiny_template):
        tiny_template.save(tmp_path / "tiny.obj")
        args = ["generate", "--out", str(tmp_path / "d"), "--split", "val", "--count", "2", "--image-size", "32",
                "--workers", "1", "--template", str(tmp_path / "tiny.obj")]
        res = CliRunner().invoke(cli, args)
        assert res.exit_code == 0, res.output
        assert json.loads(res.output[res.output.index("{"):])["quality"]["samples"] == 2
        res = CliRunner().invoke(cli, ["export-sample", str(tmp_path / "d" / "val"), "1", str(tmp_path / "s")])
        assert res.exit_code == 0 and (tmp_path / "s" / "gt_mesh.obj").is_file()
        res = CliRunner().invoke(cli, ["fit", str(tmp_path / "s"), "--template", str(tmp_path / "tiny.obj"),
                                       "--method", "rigid-icp", "--out", str(tmp_path / "f")])
        assert res.exit_code == 0 and "mean vertex error" in res.output

    def test_cli(self, tmp_path):
        res = CliRunner().invoke(cli, ["generate", "--out", str(tmp_path), "--count", "0"])
        assert res.exit_code == 2 and "count must be a positive integer" in res.output
        res = CliRunner().invoke(cli, ["export-sample", str(tmp_path / "nope"), "0", str(tmp_path / "o")])
        assert res.exit_code == 2 and "not a dataset split" in res.output
