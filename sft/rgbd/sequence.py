"""A camera's RGB-D sequence, prepared frame by frame with one table frame and one crop.

A tracked sequence is seen by one fixed camera, and the tracker compares each frame's estimate with
the last in one world frame and one image. :func:`~sft.rgbd.prepare.prepare_rgbd` takes the table
frame from the cloth it sees (its centre and principal axes on the table plane) and crops around
it, so two frames prepared alone get two cameras. Here the first frame is prepared as ``sft fit``
prepares one (cleaning, the registration and focal checks, the table plane, the cloth, the scale,
the crop), and what it found is kept in a :class:`SequenceCamera`: the intrinsics (focal length
corrected), the registration correction, the table plane and frame, the scale and the crop window.
Every later frame is cleaned, re-registered by the same correction, segmented on the same table
plane (:func:`~sft.rgbd.scene.analyse_scene` with the plane given) and cropped to the same window,
so all frames share one camera. A cloth that moves out of the window is cut at its edge (the share
of cloth pixels outside is recorded per frame).

Layouts (:func:`raw_sequence_files`):

- ``SEQ/color/<n>.png`` (or ``SEQ/rgb/``; any image OpenCV reads) and ``SEQ/depth/<n>.png``
  (16-bit) or ``.npy`` (metres), with ``SEQ/intrinsics.json`` (Open3D ``PinholeCameraIntrinsic``)
  or a ``camera.json`` without a pose: the layout of Open3D's RGB-D datasets. Without ``color/``
  the camera is depth-only.
- ``SEQ/<name><n>/`` numbered folders, each holding a camera's files as ``sft fit`` reads them
  (``rgb.png`` or none, ``depth.png`` or ``depth.npy``, ``intrinsics.json``).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from sft.camera import Camera
from sft.errors import InputError
from sft.rgbd.clean import clean_depth, fill_small_holes
from sft.rgbd.io import RGBD, camera_files, pose_free_camera_file, read_rgbd, register_depth
from sft.rgbd.prepare import Prepared, cropped_observation, prepare_rgbd
from sft.rgbd.scene import analyse_scene
from sft.settings import Settings, check_bool, check_int, check_positive
from sft.template import Template

__all__ = ["PrepareSettings", "RawFrameFiles", "RawSequence", "SequenceCamera", "consecutive_frames", "numbered_paths",
           "prepare_like", "raw_sequence_files", "sequence_camera"]

# A later frame's cloth is looked for within this share of the image's size of the frame before's.
GRABCUT_MARGIN = 0.05

_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


@dataclass(frozen=True)
class PrepareSettings(Settings):
    """How a camera's frames are read and prepared (:func:`~sft.rgbd.prepare.prepare_rgbd`).

    Attributes:
        depth_scale: depth PNG units per metre (1000: millimetres).
        metres_per_unit: the template's scale (1: a metric template); ignored with ``fit_scale``.
        fit_scale: estimate the scale from the first frame's visible cloth area.
        clean: clean the depth (flying pixels, speckle, small holes).
        align: check the depth-to-colour registration against the cloth on the first frame and
            apply its correction to every frame.
        calibrate_focal: check the focal length against the texture on the first frame and apply
            its correction to every frame.
        working_size: side of the square working image, pixels (at least 16).
        segmentation_resolution: every frame after the first finds the cloth (GrabCut) at this
            many times the working image's resolution, at most the camera's own (>= 0; 0, the
            default: at the camera's own). The observation is the crop brought down to
            ``working_size``; 2 segments a 640 x 480 camera's frame at about half its size, in
            well under the time, for a mask a little less exact at the cloth's border.
    """

    depth_scale: float = 1000.0
    metres_per_unit: float = 1.0
    fit_scale: bool = False
    clean: bool = True
    align: bool = True
    calibrate_focal: bool = True
    working_size: int = 128
    segmentation_resolution: float = 0.0

    def _check(self) -> None:
        check_positive("depth_scale", self.depth_scale)
        check_positive("metres_per_unit", self.metres_per_unit)
        for name in ("fit_scale", "clean", "align", "calibrate_focal"):
            check_bool(name, getattr(self, name))
        check_int("working_size", self.working_size, minimum=16)
        check_positive("segmentation_resolution", self.segmentation_resolution, allow_zero=True)


@dataclass(frozen=True)
class SequenceCamera:
    """What the first frame's preparation found, kept for every frame of the sequence.

    Attributes:
        width, height: the camera's image size, pixels.
        intrinsics: (3, 3) the camera's intrinsics as given (row-major nested tuples).
        focal_scale: the focal correction applied (1: none).
        registration: (3, 3) the depth-to-colour correction applied to the depth, or None.
        plane: (4,) the table plane in the camera frame, metres (``n . p + d = 0``).
        world_to_camera: (4, 4) the table frame, metres.
        metres_per_unit: the template's scale.
        window: ``(x0, y0, side)`` the crop in the camera's image, pixels.
        size: the working image's side, pixels.
        clean: whether the depth is cleaned.
        colour: whether the frames have colour.
    """

    width: int
    height: int
    intrinsics: tuple
    focal_scale: float
    registration: tuple | None
    plane: tuple
    world_to_camera: tuple
    metres_per_unit: float
    window: tuple
    size: int
    clean: bool
    colour: bool

    def to_dict(self) -> dict:
        return {k: _lists(v) for k, v in self.__dict__.items()}

    @classmethod
    def from_dict(cls, data) -> SequenceCamera:
        """Raises: InputError: not a :meth:`to_dict` record."""
        try:
            return cls(width=int(data["width"]), height=int(data["height"]), intrinsics=_tuples(data["intrinsics"], (3, 3)),
                       focal_scale=float(data["focal_scale"]),
                       registration=None if data["registration"] is None else _tuples(data["registration"], (3, 3)),
                       plane=_tuples(data["plane"], (4,)), world_to_camera=_tuples(data["world_to_camera"], (4, 4)),
                       metres_per_unit=float(data["metres_per_unit"]),
                       window=tuple(int(v) for v in data["window"]), size=int(data["size"]), clean=bool(data["clean"]),
                       colour=bool(data["colour"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"not a sequence camera record ({type(exc).__name__}: {exc})") from None

    def camera(self) -> Camera:
        """The camera of the full image, focal length corrected, without a pose."""
        k = torch.tensor(self.intrinsics, dtype=torch.float64)
        k[0, 0] *= self.focal_scale
        k[1, 1] *= self.focal_scale
        return Camera(k.float(), None, width=self.width, height=self.height)


def _lists(v):
    return [_lists(x) for x in v] if isinstance(v, tuple) else v


def _tuples(values, shape: tuple[int, ...]) -> tuple:
    a = np.asarray(values, dtype=np.float64)
    if a.shape != shape or not np.isfinite(a).all():
        raise ValueError(f"expected finite values of shape {shape}, got {a.shape}")
    return tuple(map(tuple, a.tolist())) if len(shape) == 2 else tuple(a.tolist())


def sequence_camera(prepared: Prepared, frame: RGBD) -> SequenceCamera:
    """The :class:`SequenceCamera` of a first frame ``frame`` and its preparation ``prepared``
    (made with a working size)."""
    info = prepared.info
    if "crop" not in info:
        raise InputError("a sequence's first frame must be prepared with a working size (a crop)")
    focal = info.get("focal") or {}
    scale = float(focal["scale"]) if focal.get("applied") else 1.0
    reg = info.get("registration") or {}
    rotation = _tuples(reg["rotation"], (3, 3)) if reg.get("evidence") else None
    crop = info["crop"]
    return SequenceCamera(width=frame.camera.width, height=frame.camera.height,
                          intrinsics=_tuples(frame.camera.intrinsics[0].double().numpy(), (3, 3)), focal_scale=scale,
                          registration=rotation, plane=_tuples(prepared.scene.plane, (4,)),
                          world_to_camera=_tuples(prepared.scene.world_to_camera, (4, 4)),
                          metres_per_unit=float(prepared.metres_per_unit), window=(crop["x0"], crop["y0"], crop["side"]),
                          size=int(crop["size"]), clean=bool(info["cleaned"]), colour=frame.rgb is not None)


def prepare_like(frame: RGBD, template: Template, camera: SequenceCamera, *, previous: np.ndarray | None = None,
                 seed: int = 0, segmentation_resolution: float = 0.0) -> Prepared:
    """Prepare a later frame of a sequence with the first frame's :class:`SequenceCamera`: the
    same cleaning, registration correction, table plane and frame, scale and crop.

    Args:
        previous: (H, W) bool the cloth's mask in the frame before, when known: the cloth is
            looked for near it (within :data:`GRABCUT_MARGIN` of the image's size) and wherever it
            stands above the table (:func:`~sft.rgbd.scene.analyse_scene`'s ``grabcut_within``).
        segmentation_resolution: GrabCut runs at this many times the resolution of the working
            image (the crop at ``camera.size``), at most the camera's own; 0: at the camera's own
            (:attr:`PrepareSettings.segmentation_resolution`).

    Returns:
        :class:`~sft.rgbd.prepare.Prepared`, its observation in the sequence's camera; ``info``
        holds the segmentation's counts and ``outside_crop``, the share of cloth pixels the crop
        cut off.

    Raises:
        InputError: the frame was taken by another camera (size, intrinsics, colour or depth
            only), or the cloth is not found on the table plane or not in the crop.
    """
    if (frame.camera.width, frame.camera.height) != (camera.width, camera.height):
        raise InputError(f"its images are {frame.camera.width} x {frame.camera.height}, the first frame's "
                         f"{camera.width} x {camera.height}")
    given = frame.camera.intrinsics[0].double()
    if not torch.allclose(given, torch.tensor(camera.intrinsics, dtype=torch.float64), rtol=1e-6, atol=1e-6):
        raise InputError("its camera intrinsics differ from the first frame's (a sequence is seen by one camera)")
    if (frame.rgb is not None) != camera.colour:
        raise InputError("it has no colour image and the first frame has one" if camera.colour else
                         "it has a colour image and the first frame has none")
    cam = camera.camera()
    depth = clean_depth(frame.depth) if camera.clean else frame.depth
    if camera.registration is not None:
        transform = np.eye(4)
        transform[:3, :3] = np.asarray(camera.registration)
        depth = register_depth(depth, cam, cam, transform)
        if camera.clean:
            depth = fill_small_holes(depth)
    mpu = camera.metres_per_unit
    within = None
    if previous is not None and previous.shape == depth.shape and previous.any():
        r = max(1, int(round(GRABCUT_MARGIN * max(camera.width, camera.height))))
        within = cv2.dilate(previous.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_RECT, (2 * r + 1, 2 * r + 1))) > 0
    x0, y0, side = camera.window
    scale = min(1.0, segmentation_resolution * camera.size / side) if segmentation_resolution > 0 else 1.0
    scene = analyse_scene(frame.rgb, depth, cam, template, metres_per_unit=mpu, plane=np.asarray(camera.plane), seed=seed,
                          grabcut_within=within, grabcut_scale=scale)
    inside = np.zeros_like(scene.mask)
    inside[max(y0, 0):max(y0 + side, 0), max(x0, 0):max(x0 + side, 0)] = True
    outside = float((scene.mask & ~inside).sum() / max(int(scene.mask.sum()), 1))
    w2c = np.asarray(camera.world_to_camera, dtype=np.float64)
    obs, crop = cropped_observation(frame.rgb, depth, scene.mask, cam.intrinsics[0], w2c, mpu, camera.window, camera.size)
    info = {"metres_per_unit": mpu, "scene": {k: v for k, v in scene.info.items() if k != "plane"}, "crop": crop,
            "outside_crop": outside, "colour": camera.colour}
    return Prepared(observation=obs, metres_per_unit=mpu, scene=scene, info=info)


@dataclass(frozen=True)
class RawFrameFiles:
    """One frame's files: ``rgb`` None for a depth-only camera."""

    name: str
    rgb: Path | None
    depth: Path
    intrinsics: Path


def raw_sequence_files(folder: str | os.PathLike) -> list[RawFrameFiles] | None:
    """The frames of a camera's RGB-D sequence in ``folder``, in frame order (see the module
    notes for the layouts); None when ``folder`` holds neither layout (a folder of observation
    folders, say).

    Raises:
        InputError: a gap in the numbering or two files of one number (naming them), a colour
            image without its depth image or the reverse, or a numbered folder that is not a
            camera's files beside others that are.
    """
    folder = Path(folder)
    if not folder.is_dir():
        return None
    colour_dir = next((folder / n for n in ("color", "colour", "rgb") if (folder / n).is_dir()), None)
    if (folder / "depth").is_dir():
        intrinsics = pose_free_camera_file(folder)
        if intrinsics is None:
            raise InputError(f"{folder}: a depth/ folder but no intrinsics.json (or camera.json without a pose) beside it")
        depths = _numbered_files(folder / "depth", _IMAGE_SUFFIXES + (".npy",))
        colours = _numbered_files(colour_dir, _IMAGE_SUFFIXES) if colour_dir is not None else None
        if colours is not None and set(colours) != set(depths):
            only_c, only_d = sorted(set(colours) - set(depths)), sorted(set(depths) - set(colours))
            what = (f"colour image {colours[only_c[0]].name} has no depth image" if only_c else
                    f"depth image {depths[only_d[0]].name} has no colour image")
            raise InputError(f"{folder}: frame {(only_c or only_d)[0]}: {what}")
        order = consecutive_frames(depths, folder / "depth")
        return [RawFrameFiles(depths[n].stem, None if colours is None else colours[n], depths[n], intrinsics) for n in order]
    subs = numbered_paths(p for p in folder.iterdir() if p.is_dir() and not p.name.startswith("."))
    if not subs:
        return None
    order = consecutive_frames(subs, folder)
    frames = [(subs[n], camera_files(subs[n])) for n in order]
    if all(f is None for _, f in frames):
        return None
    bad = next((sub for sub, f in frames if f is None), None)
    if bad is not None:
        raise InputError(f"{folder}: frame {bad.name} holds no camera files (rgb.png, depth.png, intrinsics.json) "
                         "while other frames do")
    return [RawFrameFiles(sub.name, *files) for sub, files in frames]


def numbered_paths(paths) -> dict[int, Path]:
    """``{frame number: path}`` of the ``paths`` whose names (files: without the suffix) end in a
    number; the others are left out.

    Raises:
        InputError: two paths of one number.
    """
    out: dict[int, Path] = {}
    for p in sorted(paths):
        m = re.search(r"(\d+)$", p.stem if p.is_file() else p.name)
        if m is None:
            continue
        n = int(m.group(1))
        if n in out:
            raise InputError(f"{p.parent}: frames {out[n].name} and {p.name} have the same number {n}")
        out[n] = p
    return out


def _numbered_files(folder: Path, suffixes: tuple[str, ...]) -> dict[int, Path]:
    files = numbered_paths(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in suffixes)
    if not files:
        raise InputError(f"{folder}: no numbered images ({', '.join(suffixes)})")
    return files


def consecutive_frames(numbered: dict[int, Path], folder: Path) -> list[int]:
    """The frame numbers of ``numbered`` in order.

    Raises:
        InputError: a gap in the numbering (naming the first missing frame and its neighbours).
    """
    order = sorted(numbered)
    for a, b in zip(order, order[1:]):
        if b != a + 1:
            raise InputError(f"{folder}: a gap in the frame numbering: frame {a + 1} is missing between "
                             f"{numbered[a].name} and {numbered[b].name}")
    return order


class RawSequence:
    """A camera's RGB-D sequence whose frames are prepared as they are loaded: the first one
    loaded as ``sft fit`` prepares a frame (its :class:`SequenceCamera` kept in :attr:`camera`),
    every later one by :func:`prepare_like`.

    Args:
        files: the frames (:func:`raw_sequence_files`).
        template: the cloth.
        settings: :class:`PrepareSettings`.
        camera: the sequence's camera when known (a resumed track): every frame is then prepared
            with it.

    Iterating gives one frame per file, with ``name`` and ``load()`` (the prepared
    :class:`~sft.Observation`, ready for :func:`sft.track`); :attr:`info` holds each loaded
    frame's preparation record by name, :attr:`last` the name and
    :class:`~sft.rgbd.prepare.Prepared` of the frame loaded last.
    """

    def __init__(self, files: list[RawFrameFiles], template: Template, settings: PrepareSettings | None = None,
                 camera: SequenceCamera | None = None):
        self.files = list(files)
        self.template = template
        self.settings = PrepareSettings() if settings is None else settings
        if not isinstance(self.settings, PrepareSettings):
            raise InputError(f"settings must be a PrepareSettings, got {type(self.settings).__name__}")
        self.camera = camera
        self.info: dict[str, dict] = {}
        self.last: tuple[str, Prepared] | None = None
        self._mask: np.ndarray | None = None  # the last frame's cloth mask, full image

    def __len__(self) -> int:
        return len(self.files)

    def __iter__(self):
        return (_RawFrame(self, f) for f in self.files)

    def __getitem__(self, index: int) -> _RawFrame:
        return _RawFrame(self, self.files[index])

    def prepare(self, files: RawFrameFiles) -> Prepared:
        """Read and prepare one frame (see the class notes).

        Raises:
            InputError: unreadable files, another camera, no cloth found.
        """
        import time

        start = time.perf_counter()
        s = self.settings
        frame = read_rgbd(files.rgb, files.depth, files.intrinsics, depth_scale=s.depth_scale)
        if self.camera is None:
            prepared = prepare_rgbd(frame, self.template, metres_per_unit=s.metres_per_unit, fit_scale=s.fit_scale,
                                    clean=s.clean, align=s.align, calibrate_focal=s.calibrate_focal,
                                    working_size=s.working_size)
            self.camera = sequence_camera(prepared, frame)
            prepared.info["outside_crop"] = 0.0
            prepared.info["first"] = True
        else:
            prepared = prepare_like(frame, self.template, self.camera, previous=self._mask,
                                    segmentation_resolution=s.segmentation_resolution)
        self._mask = prepared.scene.mask
        prepared.info["seconds"] = time.perf_counter() - start
        self.info[files.name] = prepared.info
        self.last = (files.name, prepared)
        return prepared


class _RawFrame:
    def __init__(self, sequence: RawSequence, files: RawFrameFiles):
        self.sequence, self.files, self.name = sequence, files, files.name

    def load(self):
        return self.sequence.prepare(self.files).observation

    def __repr__(self) -> str:
        return f"RawFrame({self.name!r})"

