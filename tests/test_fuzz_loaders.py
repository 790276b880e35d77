"""Fuzz every file loader: random, truncated and ill-typed files must give a valid result or an
:class:`~sft.errors.InputError` naming the file, never another exception, a crash or a hang.

Each test starts from valid files made in a fixture and mutates one or two of them: truncation,
flipped bytes, a random tail, random bytes, an empty or missing file, JSON of random structure or
with valid keys holding wrong values (NaN, negative, huge, strings, nested lists), images of the
wrong bit depth, channel count or size, ``.npy`` arrays of the wrong dtype or shape, meshes with
bad lines or header counts. Hypothesis runs derandomized, so CI sees the same examples every time.
"""

from __future__ import annotations

import copy
import faulthandler
import json
import math
import re
import shutil
import signal
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, currently_in_test_context, event, example, given, settings
from hypothesis import strategies as st

import sft
from sft.data import generate_split, load_split
from sft.errors import InputError
from sft.learned.checkpoint import load_checkpoint, load_model, save_checkpoint
from sft.learned.model import DeformNet, DeformNetConfig
from sft.rgbd.io import RGBD, read_extrinsics, read_rgbd
from sft.template_from_mesh import template_from_mesh

CALL_LIMIT_S = 10.0  # one loader call on these small files takes milliseconds


def fuzz(max_examples: int):
    return settings(
        max_examples=max_examples,
        deadline=None,
        derandomize=True,
        database=None,
        suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow, HealthCheck.data_too_large],
    )


class _Hang(BaseException):
    """Not an ``Exception``, so that a loader's ``except Exception`` cannot swallow it."""


def _alarm(signum, frame):
    raise _Hang(f"the call ran longer than {CALL_LIMIT_S} s")


_HANG_REPORT = {"file": None}


@pytest.fixture(autouse=True, scope="module")
def _hang_report(request):
    """Where a hang in C code dumps its traceback: pytest's own copy of stderr, which its output
    capture leaves alone (plain stderr is captured, and lost when the process exits)."""
    try:
        from _pytest.faulthandler import fault_handler_stderr_fd_key

        _HANG_REPORT["file"] = request.config.stash[fault_handler_stderr_fd_key]
    except (ImportError, KeyError):
        _HANG_REPORT["file"] = None
    yield
    _HANG_REPORT["file"] = None


def _call(root: Path, fn, *args, **kwargs):
    """``fn(*args, **kwargs)``: its result, or the :class:`InputError` it raised (which must name a
    file under ``root``). Anything else fails the test, and so does a call slower than the limit."""
    has_alarm = hasattr(signal, "setitimer")
    if has_alarm:
        previous = signal.signal(signal.SIGALRM, _alarm)
        signal.setitimer(signal.ITIMER_REAL, CALL_LIMIT_S)
    # Last resort against a hang inside C code (no Python signal handler runs there): dump and exit.
    faulthandler.dump_traceback_later(6 * CALL_LIMIT_S, exit=True, file=_HANG_REPORT["file"] or sys.stderr)
    start = time.perf_counter()
    try:
        result = fn(*args, **kwargs)
    except InputError as exc:
        assert str(root) in str(exc), f"the message does not name the file: {exc}"
        result = exc
    except _Hang:
        pytest.fail(f"{fn.__qualname__} hung (over {CALL_LIMIT_S} s)")
    except Exception as exc:  # noqa: BLE001 - this is what the test looks for
        pytest.fail(f"{fn.__qualname__} raised {type(exc).__name__} instead of InputError: {exc}")
    finally:
        faulthandler.cancel_dump_traceback_later()
        if has_alarm:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, previous)
    elapsed = time.perf_counter() - start
    if currently_in_test_context():  # for --hypothesis-show-statistics: which outcomes the examples reach
        event(f"{fn.__qualname__}: " + (re.sub(r"\S*/", "", str(result))[:60] if isinstance(result, InputError) else "valid"))
    assert elapsed < CALL_LIMIT_S, f"{fn.__qualname__} took {elapsed:.1f} s"
    return result


# --------------------------------------------------------------------------- strategies
def _flip(data: bytes, flips) -> bytes:
    out = bytearray(data)
    for pos, mask in flips:
        out[pos % len(out)] ^= mask
    return bytes(out)


def mutated_bytes(original: bytes) -> st.SearchStrategy[bytes]:
    """Empty, truncated, bytes flipped, a random tail after a prefix, or random bytes."""
    n = len(original)
    return st.one_of(
        st.just(b""),
        st.integers(0, n - 1).map(lambda k: original[:k]),
        st.lists(st.tuples(st.integers(0, n - 1), st.integers(1, 255)), min_size=1, max_size=8).map(
            lambda flips: _flip(original, flips)
        ),
        st.tuples(st.integers(0, n), st.binary(min_size=1, max_size=64)).map(lambda kt: original[: kt[0]] + kt[1]),
        st.binary(min_size=1, max_size=512),
    )


SPECIAL_VALUES = [
    math.nan, math.inf, -math.inf, -1, 0, -0.0, 0.5, 1.5, 1e-320, 1e308, -1e308, 10**400, -(10**400),
    "12", "", "abc", True, False, None, [], {}, [[1.0, 2.0], [3.0]], [[[1.0]]], {"a": [1, 2]},
]
JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8) | st.sampled_from(SPECIAL_VALUES),
    lambda kids: st.lists(kids, max_size=5) | st.dictionaries(st.text(max_size=8), kids, max_size=5),
    max_leaves=16,
)
BAD_VALUES = st.sampled_from(SPECIAL_VALUES) | JSON_VALUES


def _edit(draw, value):
    """``value`` with one leaf, somewhere in it, replaced or dropped."""
    if isinstance(value, (dict, list)) and value:
        keys = sorted(value) if isinstance(value, dict) else range(len(value))
        key = draw(st.sampled_from(list(keys)))
        action = draw(st.sampled_from(["recurse", "replace", "drop"]))
        if action == "drop":
            del value[key]
        elif action == "replace":
            value[key] = draw(BAD_VALUES)
        else:
            value[key] = _edit(draw, value[key])
        return value
    return draw(BAD_VALUES)


@st.composite
def edited_json(draw, valid) -> bytes:
    """The valid JSON document with one to three leaves replaced by wrong types or values, or dropped."""
    data = copy.deepcopy(valid)
    for _ in range(draw(st.integers(1, 3))):
        data = _edit(draw, data)
    return json.dumps(data).encode()


@st.composite
def one_bad_field(draw, valid) -> bytes:
    """The valid JSON object with one top-level field set to a special value (NaN, huge, a string, ...)."""
    data = copy.deepcopy(valid)
    if isinstance(data, dict):
        data[draw(st.sampled_from(sorted(data)))] = draw(st.sampled_from(SPECIAL_VALUES))
    else:
        data[draw(st.integers(0, len(data) - 1))] = draw(st.sampled_from(SPECIAL_VALUES))
    return json.dumps(data).encode()


def json_files(valid) -> st.SearchStrategy[bytes]:
    """A JSON file: one or more fields of ``valid`` wrong, random JSON, or mutated bytes."""
    return st.sampled_from(["field", "edit", "random", "bytes"]).flatmap(
        lambda kind: {
            "field": one_bad_field(valid),
            "edit": edited_json(valid),
            "random": JSON_VALUES.map(lambda v: json.dumps(v).encode()),
            "bytes": mutated_bytes(json.dumps(valid).encode()),
        }[kind]
    )


def _fill(draw, shape, dtype) -> np.ndarray:
    rng = np.random.default_rng(draw(st.integers(0, 2**16)))
    kind = draw(st.sampled_from(["random", "zeros", "max", "special"]))
    dtype = np.dtype(dtype)
    if kind == "zeros":
        return np.zeros(shape, dtype)
    if dtype.kind in "ui":
        info = np.iinfo(dtype)
        if kind == "max":
            return np.full(shape, info.max, dtype)
        return rng.integers(info.min, info.max, size=shape, endpoint=True).astype(dtype)
    if dtype.kind == "b":
        return rng.random(shape) > 0.5
    base = rng.random(shape).astype(dtype)
    if kind == "max":
        return np.full(shape, np.finfo(dtype).max, dtype)
    if kind == "special" and base.size:
        flat = base.reshape(-1)
        value = draw(st.sampled_from([np.nan, np.inf, -np.inf, -1.0, 1e300, 1e-300]))
        with np.errstate(over="ignore"):
            flat[rng.integers(0, flat.size, size=max(1, flat.size // 10))] = value
    return base


@st.composite
def image_files(draw, size: tuple[int, int]) -> bytes:
    """An image file of the right or a wrong size, 1, 3 or 4 channels, 8 or 16 bits or float."""
    h, w = draw(st.just(size) | st.sampled_from([(size[0], size[1] + 1), (size[1] + 3, size[0]), (1, 1), (5, 7)]))
    channels = draw(st.sampled_from([0, 1, 3, 4]))  # 0: a 2-D array
    dtype = draw(st.sampled_from([np.uint8, np.uint16, np.float32]))
    shape = (h, w) if channels == 0 else (h, w, channels)
    image = _fill(draw, shape, dtype)
    ext = ".tiff" if dtype is np.float32 else draw(st.sampled_from([".png", ".png", ".tiff"]))
    if dtype is np.uint8 and channels in (0, 1, 3):
        ext = draw(st.sampled_from([ext, ".jpg", ".bmp"]))
    ok, buf = cv2.imencode(ext, image)
    assert ok, (ext, shape, dtype)
    return buf.tobytes()


FLOAT_DTYPES = ["<f4", ">f4", "<f8", "<f2"]
OTHER_DTYPES = ["<i2", "<u2", "|u1", "|b1", "<c8", "<U3", "O", "<f4,<f4"]


@st.composite
def npy_files(draw, shape: tuple[int, ...]) -> bytes:
    """A ``.npy`` file of the expected or a wrong shape, float or another dtype (object arrays
    pickled); half the time the expected shape and a float dtype, whose values are then the test."""
    import io

    wrong_shapes = [shape + (1,), shape + (3,), (1,) + shape, (), (0,), shape[:1], (2, 2), (0,) + shape[1:]]
    shape = draw(st.sampled_from([shape]) | st.sampled_from(wrong_shapes))
    dtype = np.dtype(draw(st.sampled_from(FLOAT_DTYPES) | st.sampled_from(OTHER_DTYPES)))
    if dtype.kind in "fuib":
        array = _fill(draw, shape, dtype)
    elif dtype.kind == "c":
        array = _fill(draw, shape, np.float32).astype(dtype)
    else:
        array = np.zeros(shape, dtype)
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=True)
    return buf.getvalue()


OBJ_LINES = st.one_of(
    st.builds(lambda xs: "v " + " ".join(xs), st.lists(st.sampled_from(["0", "1", "-1", "nan", "inf", "1e300", "x", "1e-300"]), max_size=4)),
    st.builds(lambda xs: "vt " + " ".join(xs), st.lists(st.sampled_from(["0", "1", "0.5", "nan", "-2", "q"]), max_size=3)),
    st.builds(
        lambda ids: "f " + " ".join(ids),
        st.lists(
            st.builds(lambda a, b: f"{a}/{b}" if b is not None else str(a), st.integers(-40, 40) | st.sampled_from(["a", "", "1.5"]), st.none() | st.integers(-40, 40)),
            max_size=5,
        ),
    ),
    st.sampled_from(["mtllib missing.mtl", "usemtl nothing", "vn 0 0 1", "o x", "g", "s off", "f", "v", ""]),
)


@st.composite
def obj_files(draw, original: bytes) -> bytes:
    """The OBJ with lines replaced, inserted or dropped (bad indices, NaN, too few numbers, ...)."""
    lines = original.decode().splitlines()
    for _ in range(draw(st.integers(1, 4))):
        i = draw(st.integers(0, len(lines) - 1))
        action = draw(st.sampled_from(["replace", "insert", "drop"]))
        if action == "drop" and len(lines) > 1:
            del lines[i]
        elif action == "insert":
            lines.insert(i, draw(OBJ_LINES))
        else:
            lines[i] = draw(OBJ_LINES)
    return ("\n".join(lines) + "\n").encode()


@st.composite
def ply_files(draw, original: bytes) -> bytes:
    """The PLY with its header edited: element counts (up to absurd ones), format, property types."""
    header_end = original.index(b"end_header\n") + len(b"end_header\n")
    header, body = original[:header_end].decode(), original[header_end:]
    counts = st.integers(0, 100) | st.sampled_from([10**6, 10**8, 10**9, 2**31 - 1, 2**32, 2**63, -1])
    action = draw(st.sampled_from(["vertex", "face", "format", "property"]))
    if action in ("vertex", "face"):
        header = re.sub(rf"element {action} \d+", f"element {action} {draw(counts)}", header)
    elif action == "format":
        fmt = draw(st.sampled_from(["ascii", "binary_big_endian", "binary_little_endian", "nonsense"]))
        header = re.sub(r"format \S+", f"format {fmt}", header)
    else:
        new = draw(st.sampled_from(["char", "uchar", "int", "uint", "float", "double", "list uchar float", "list int int", "bogus"]))
        header = re.sub(r"property double x", f"property {new} x", header)
    return header.encode() + body


# --------------------------------------------------------------------------- valid files
class _Examples(dict):
    """The valid files, with a short repr for hypothesis' failure reports."""

    def __repr__(self) -> str:
        return f"<valid examples: {', '.join(self)}>"


def _files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


@pytest.fixture(scope="module")
def valid(tmp_path_factory) -> dict:
    """Valid example files of every format, as bytes (and a split folder to copy)."""
    root = tmp_path_factory.mktemp("fuzz-valid")
    out = _Examples()
    obs = sft.Observation.load(sft.example_path("towel-fold"))
    out["obs_png"] = _files(obs.save(root / "obs_png"))
    out["obs_npy"] = _files(obs.save(root / "obs_npy", depth_format="npy"))
    out["obs_size"] = (obs.height, obs.width)
    out["camera_sft"] = json.loads(out["obs_png"]["camera.json"])
    obs.camera.save(root / "o3d.json", format="open3d")
    out["camera_open3d"] = json.loads((root / "o3d.json").read_text())

    sensor = sft.example_path("towel-sensor")
    out["sensor"] = {name: (sensor / name).read_bytes() for name in ("rgb.png", "depth.png", "intrinsics.json")}
    raw = cv2.imread(str(sensor / "depth.png"), cv2.IMREAD_UNCHANGED)
    out["sensor_size"] = raw.shape[:2]
    np.save(root / "depth.npy", raw.astype(np.float32) / 1000.0)
    out["sensor"]["depth.npy"] = (root / "depth.npy").read_bytes()
    rot = cv2.Rodrigues(np.array([0.0, 0.01, 0.0]))[0]
    out["extrinsics"] = [
        {"depth_to_color": np.eye(4).tolist()},
        {"rotation": rot.tolist(), "translation": [0.01, 0.0, 0.0]},
        np.eye(4).tolist(),
    ]

    template = sft.Template.grid(2.0, 3.0, 5, 7, texture_px_per_unit=16)
    out["template"] = template
    out["mesh_obj"] = _files(template.save(root / "mesh_obj" / "cloth.obj").parent)
    out["mesh_ply"] = _files(template.save(root / "mesh_ply" / "cloth.ply").parent)

    config = DeformNetConfig(num_verts=template.num_verts, image_size=(16, 16), modalities=("depth",), feature_dim=8, hidden_dim=8, decoder_layers=3)
    net = DeformNet(config, template.uvs)
    out["checkpoint"] = save_checkpoint(root / "net.pt", net, template).read_bytes()
    out["checkpoint_state"] = torch.load(root / "net.pt", weights_only=True)

    small = sft.Template.grid(1.0, 1.4, 3, 4, texture_px_per_unit=16)
    generate_split(root / "data", split="train", template=small, workers=1, seed=3, count=1, image_size=(16, 16), progress=False)
    out["split"] = root / "data" / "train"
    return out


@pytest.fixture
def scratch(tmp_path):
    """A fresh folder per hypothesis example (``tmp_path`` is shared by all examples of a test);
    the previous example's folder is removed, so a run does not leave hundreds of them behind."""
    made: list[Path] = []

    def make() -> Path:
        while made:
            shutil.rmtree(made.pop(), ignore_errors=True)
        made.append(Path(tempfile.mkdtemp(dir=tmp_path)))
        return made[-1]

    yield make
    while made:
        shutil.rmtree(made.pop(), ignore_errors=True)


def _write(folder: Path, files: dict[str, bytes | None]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for name, data in files.items():
        if data is not None:
            (folder / name).write_bytes(data)
        elif (folder / name).exists():
            (folder / name).unlink()


def _file_mutation(data, name: str, original: bytes, *, image_size=None, npy_shape=None, json_valid=None) -> bytes | None:
    """A mutation of file ``name`` suited to its format (more often than raw bytes); ``None`` deletes it."""
    structured = [strategy(arg) for arg, strategy in ((image_size, image_files), (npy_shape, npy_files), (json_valid, json_files)) if arg is not None]
    kind = data.draw(st.sampled_from((["structured"] * 2 if structured else []) + ["bytes", "delete"]), label=f"{name} mutation")
    if kind == "delete":
        return None
    return data.draw(structured[0] if kind == "structured" else mutated_bytes(original), label=name)


def _check_observation_folder(folder: Path, files: dict[str, bytes | None]) -> None:
    """Write ``files`` into ``folder``: loading it gives an Observation or our InputError."""
    _write(folder, files)
    result = _call(folder, sft.Observation.load, folder)
    assert isinstance(result, (sft.Observation, InputError))


# --------------------------------------------------------------------------- the loaders
@fuzz(500)
@given(data=st.data())
def test_fuzz_observation_load(valid, scratch, data):
    variant = data.draw(st.sampled_from(["obs_png", "obs_npy"]), label="variant")
    files = dict(valid[variant])
    size = valid["obs_size"]
    for name in data.draw(st.lists(st.sampled_from(sorted(files)), min_size=1, max_size=2, unique=True), label="files"):
        files[name] = _file_mutation(
            data, name, files[name],
            image_size=size if name.endswith(".png") else None,
            npy_shape=size if name.endswith(".npy") else None,
            json_valid=valid["camera_sft"] if name.endswith(".json") else None,
        )
    _check_observation_folder(scratch(), files)


@fuzz(250)
@given(data=st.data())
def test_fuzz_observation_camera_fields(valid, scratch, data):
    """Every field of camera.json (``depth_scale`` included) set to each special value, the rest valid."""
    files = dict(valid["obs_png"])
    camera = dict(valid["camera_sft"])
    key = data.draw(st.sampled_from(sorted(camera)), label="key")
    camera[key] = data.draw(st.sampled_from(SPECIAL_VALUES), label="value")
    files["camera.json"] = json.dumps(camera).encode()
    _check_observation_folder(scratch(), files)


@fuzz(200)
@given(data=st.data())
@example(data=None)
def test_fuzz_camera_load(valid, scratch, data):
    folder = scratch()
    path = folder / "camera.json"
    if data is None:  # deeply nested JSON: the parser's recursion limit
        path.write_text("[" * 100_000 + "]" * 100_000)
    else:
        fmt = data.draw(st.sampled_from(["camera_sft", "camera_open3d"]), label="format")
        path.write_bytes(data.draw(json_files(valid[fmt]), label="camera.json"))
    result = _call(folder, sft.Camera.load, path)
    assert isinstance(result, (sft.Camera, InputError))


def _mesh_files(data, valid, fmt: str) -> tuple[dict[str, bytes | None], str]:
    files = dict(valid[fmt])
    mesh = "cloth.obj" if fmt == "mesh_obj" else "cloth.ply"
    name = data.draw(st.sampled_from([mesh, mesh, mesh, "cloth_texture.png"] + (["cloth.obj.mtl"] if fmt == "mesh_obj" else [])), label="file")
    if name == mesh:
        structured = obj_files(files[mesh]) if fmt == "mesh_obj" else ply_files(files[mesh])
        kind = data.draw(st.sampled_from(["structured", "structured", "bytes"]), label=f"{name} mutation")
        files[name] = data.draw(structured if kind == "structured" else mutated_bytes(files[mesh]), label=name)
    else:
        files[name] = _file_mutation(data, name, files[name], image_size=(48, 32) if name.endswith(".png") else None)
    return files, mesh


@fuzz(300)
@given(data=st.data())
def test_fuzz_template_load(valid, scratch, data):
    files, mesh = _mesh_files(data, valid, data.draw(st.sampled_from(["mesh_obj", "mesh_ply"]), label="format"))
    folder = scratch()
    _write(folder, files)
    result = _call(folder, sft.Template.load, folder / mesh)
    assert isinstance(result, (sft.Template, InputError))


@fuzz(120)
@given(data=st.data())
def test_fuzz_template_from_mesh(valid, scratch, data):
    files, mesh = _mesh_files(data, valid, data.draw(st.sampled_from(["mesh_obj", "mesh_ply"]), label="format"))
    folder = scratch()
    _write(folder, files)
    result = _call(folder, template_from_mesh, folder / mesh)
    assert isinstance(result, (sft.Template, InputError))


@fuzz(300)
@given(data=st.data())
def test_fuzz_read_rgbd(valid, scratch, data):
    depth = data.draw(st.sampled_from(["depth.png", "depth.npy"]), label="depth")
    register = data.draw(st.booleans(), label="register")
    files = {name: valid["sensor"][name] for name in ("rgb.png", depth, "intrinsics.json")}
    files["extrinsics.json"] = json.dumps(valid["extrinsics"][0]).encode()
    intrinsics = json.loads(files["intrinsics.json"])
    names = sorted(files) if register else sorted(set(files) - {"extrinsics.json"})
    size = valid["sensor_size"]
    for name in data.draw(st.lists(st.sampled_from(names), min_size=1, max_size=2, unique=True), label="files"):
        files[name] = _file_mutation(
            data, name, files[name],
            image_size=size if name.endswith(".png") else None,
            npy_shape=size if name.endswith(".npy") else None,
            json_valid=(intrinsics if name == "intrinsics.json" else valid["extrinsics"][0]) if name.endswith(".json") else None,
        )
    folder = scratch()
    _write(folder, files)
    extra = {"depth_intrinsics": folder / "intrinsics.json", "depth_to_color": folder / "extrinsics.json"} if register else {}
    result = _call(folder, read_rgbd, folder / "rgb.png", folder / depth, folder / "intrinsics.json", **extra)
    assert isinstance(result, (RGBD, InputError))


@fuzz(150)
@given(data=st.data())
@example(data=None)
def test_fuzz_read_extrinsics(valid, scratch, data):
    folder = scratch()
    path = folder / "extrinsics.json"
    if data is None:
        path.write_text('{"matrix": ' + "[" * 100_000 + "]" * 100_000 + "}")
    else:
        form = data.draw(st.sampled_from(valid["extrinsics"]), label="form")
        path.write_bytes(data.draw(json_files(form), label="extrinsics.json"))
    result = _call(folder, read_extrinsics, path)
    if not isinstance(result, InputError):
        assert result.shape == (4, 4) and np.isfinite(result).all()


# What torch.save can store: no int beyond 64 bits; tensors too.
STATE_VALUES = st.one_of(
    BAD_VALUES.filter(lambda v: not isinstance(v, int) or abs(v) < 2**63),
    st.sampled_from([(), (2,), (2, 3)]).map(torch.zeros),
    st.integers(-(2**63), 2**63 - 1),
)


def _edited_state(data, state: dict) -> dict:
    """The checkpoint's contents with a field dropped or replaced (wrong type, wrong tensor shape)."""
    state = dict(state)
    key = data.draw(st.sampled_from(sorted(state)), label="key")
    action = data.draw(st.sampled_from(["drop", "replace", "edit"]), label="action")
    if action == "drop":
        del state[key]
    elif action == "replace" or not isinstance(state[key], dict) or not state[key]:
        state[key] = data.draw(STATE_VALUES, label="value")
    else:
        inner = dict(state[key])
        sub = data.draw(st.sampled_from(sorted(inner)), label="subkey")
        if isinstance(inner[sub], torch.Tensor):
            shape = data.draw(st.sampled_from([(), (1,), (3, 2), tuple(inner[sub].shape)]), label="shape")
            inner[sub] = torch.zeros(shape, dtype=data.draw(st.sampled_from([torch.float32, torch.float16, torch.int64])))
        elif data.draw(st.booleans(), label="drop sub"):
            del inner[sub]
        else:
            inner[sub] = data.draw(STATE_VALUES, label="value")
        state[key] = inner
    return state


@fuzz(150)
@given(data=st.data())
def test_fuzz_load_checkpoint(valid, scratch, data):
    folder = scratch()
    path = folder / "net.pt"
    if data.draw(st.booleans(), label="structured"):
        torch.save(_edited_state(data, valid["checkpoint_state"]), path)
    else:
        path.write_bytes(data.draw(mutated_bytes(valid["checkpoint"]), label="net.pt"))
    result = _call(folder, load_checkpoint, path)
    if isinstance(result, InputError):
        return
    assert isinstance(result, dict)
    model = _call(folder, load_model, path, valid["template"])
    assert isinstance(model, (DeformNet, InputError))


@fuzz(200)
@given(data=st.data())
def test_fuzz_load_split(valid, scratch, data):
    folder = scratch() / "train"
    sharded = data.draw(st.booleans(), label="sharded")
    part = folder / "shard-0-of-1" if sharded else folder
    shutil.copytree(valid["split"], part)
    meta = json.loads((part / "meta.json").read_text())
    if sharded:
        meta["shard"] = {"index": 0, "of": 1, "start": 0, "stop": meta["count"]}
        (part / "meta.json").write_text(json.dumps(meta))
    names = sorted(p.name for p in part.iterdir() if p.suffix in (".npy", ".json", ".obj"))
    for name in data.draw(st.lists(st.sampled_from(names), min_size=1, max_size=2, unique=True), label="files"):
        original = (part / name).read_bytes()
        shape = np.load(part / name, mmap_mode="r").shape if name.endswith(".npy") else None
        _write(part, {name: _file_mutation(data, name, original, npy_shape=shape, json_valid=meta if name == "meta.json" else None)})
    result = _call(folder, load_split, folder, allow_incomplete=True)
    if isinstance(result, InputError):
        return
    assert len(result) >= 0
    for part_arrays in result.parts:
        assert {len(a) for a in part_arrays.values()} == {len(part_arrays["done"])}
    if len(result):
        assert isinstance(result[0], dict)


# --------------------------------------------------------------------------- what fuzzing found
# Inputs that once crashed the process, hung it or raised something else than InputError; kept
# as fixed cases, since an example that fails moves hypothesis to other examples once fixed.
_TRIANGLE = "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\n"
_PLY_HEADER = "ply\nformat binary_little_endian 1.0\nelement vertex {n}\nproperty double x\nproperty double y\nproperty double z\n"
MESH_REGRESSIONS = {
    "obj index 0 (segfault)": ("cloth.obj", _TRIANGLE + "f 0/1 1/2 2/3\n"),
    "obj index one past the end (segfault)": ("cloth.obj", _TRIANGLE + "f 1/1 2/2 4/3\n"),
    "obj uv index one past the end": ("cloth.obj", _TRIANGLE + "f 1/1 2/2 3/4\n"),
    "obj NaN uv (ValueError)": ("cloth.obj", _TRIANGLE.replace("vt 0 0", "vt 0 nan") + "f 1/1 2/2 3/3\n"),
    "ply header cut after an element line (segfault)": ("cloth.ply", "ply\nformat binary_little_endian 1.0\nelement vertex 3"),
    "ply count beyond the file (8 GB, 20 s)": ("cloth.ply", _PLY_HEADER.format(n=10**8) + "end_header\n"),
    "ply count past memory (MemoryError)": ("cloth.ply", _PLY_HEADER.format(n=10**9) + "end_header\n"),
    "ply negative count (ValueError)": ("cloth.ply", _PLY_HEADER.format(n=-1) + "end_header\n"),
}


@pytest.mark.parametrize("loader", [sft.Template.load, template_from_mesh], ids=["Template.load", "template_from_mesh"])
@pytest.mark.parametrize("case", sorted(MESH_REGRESSIONS))
def test_fuzz_found_meshes(tmp_path, loader, case):
    name, text = MESH_REGRESSIONS[case]
    (tmp_path / name).write_text(text)
    result = _call(tmp_path, loader, tmp_path / name)
    # template_from_mesh ignores the file's UVs, so a NaN among them does not matter there.
    assert isinstance(result, (sft.Template, InputError) if "NaN uv" in case and loader is template_from_mesh else InputError)


CHECKPOINT_REGRESSIONS = {
    "10^11 decoder layers (hang, memory)": ("config", "decoder_layers", 10**11),
    "empty weights hiding a huge size": ("config", "hidden_dim", 0),
    "a float size": ("config", "hidden_dim", 8.0),
    "a tensor as version (RuntimeError)": (None, "version", torch.zeros(2)),
    "a tensor as format": (None, "format", torch.zeros(2)),
    "no template signature (KeyError)": (None, "template", None),
}


@pytest.mark.parametrize("case", sorted(CHECKPOINT_REGRESSIONS))
def test_fuzz_found_checkpoints(valid, tmp_path, case):
    where, key, value = CHECKPOINT_REGRESSIONS[case]
    state = copy.copy(valid["checkpoint_state"])
    if where:
        state[where] = {**state[where], key: value}
    else:
        state[key] = value
    torch.save(state, tmp_path / "net.pt")
    assert isinstance(_call(tmp_path, load_model, tmp_path / "net.pt", valid["template"]), InputError)
