"""Training samples as a depth camera gives them (``sft generate --sensor``).

Each simulated sample is also seen by the simulated sensor (:func:`sft.rgbd.sensor.render_sensor_view`:
depth noise and millimetre quantisation, grazing-angle holes, flying pixels, missing blobs, colour
noise, a table, sometimes a box beside the cloth) from a camera like a real one: 640 x 480 or
848 x 480 pixels, 0.5-1.2 m from the cloth, a horizontal field of view of 55-75 degrees, with small
focal-length and depth-to-colour registration errors. The frame then goes through what ``sft fit``
does to a camera's files (:func:`sft.rgbd.prepare.prepare_rgbd`: cleaning, the registration and
focal checks, table plane, cloth mask, table frame, crop to the split's image size), and the
prepared observation is stored beside the exact one, with the truth in its frame.

The draws come from a stream of their own (the fourth child of the sample's seed sequence), so a
split made with ``--sensor`` holds the same simulated cloths and exact renders as one made without.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
import torch

from sft.errors import InputError
from sft.settings import Settings, check_bool, check_int, check_positive, check_range

__all__ = ["SensorProtocol", "SensorSampling", "SENSOR_FIELDS", "sensor_camera", "sensor_fields", "sensor_sample",
           "truth_in_prepared_frame"]


@dataclass(frozen=True)
class SensorProtocol(Settings):
    """How the ``sensor`` protocol shows a sample to the methods.

    Attributes:
        width, height: the camera's image, pixels (at least 64 each).
        metres_per_unit: the template's scale (0.1: the 4 x 6 cloth is a 0.4 x 0.6 m towel).
        noise: the default sensor model (:class:`sft.rgbd.sensor.SensorModel`); False: exact depth
            to the millimetre and exact colour (the clean sensor frame).
        distractor: a box on the table beside the cloth.
    """

    width: int = 640
    height: int = 480
    metres_per_unit: float = 0.1
    noise: bool = True
    distractor: bool = True

    def _check(self) -> None:
        check_int("sensor.width", self.width, minimum=64)
        check_int("sensor.height", self.height, minimum=64)
        check_positive("sensor.metres_per_unit", self.metres_per_unit)
        check_bool("sensor.noise", self.noise)
        check_bool("sensor.distractor", self.distractor)


def sensor_camera(camera, width: int, height: int):
    """``camera`` (one view) at ``width`` x ``height``: the same pose, the principal point at the
    centre and the focal length that keeps its vertical field of view."""
    from sft.camera import Camera

    k = camera.intrinsics[0].clone().double()
    fov_y = 2.0 * math.atan(camera.height / (2.0 * float(k[1, 1])))
    f = height / (2.0 * math.tan(fov_y / 2.0))
    k = torch.tensor([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]], dtype=torch.float32)
    return Camera(k, camera.world_to_camera, width=width, height=height)


@dataclass(frozen=True)
class SensorSampling(Settings):
    """How ``sft generate --sensor`` draws each sample's depth camera.

    Attributes:
        resolutions: (height, width) choices, drawn uniformly.
        distance_m: range of the camera's distance to the cloth's centre, metres (a draw too close
            for the whole cloth to be in view is moved back until it is).
        fov_deg: range of the horizontal field of view, degrees.
        shorter_side_m: range of the cloth's shorter side in metres (its metres per template unit).
        distractor: probability of a box beside the cloth.
        focal_error: the focal length given to the preparation is off by up to this (relative).
        registration_deg: the depth is seen from a camera turned up to this many degrees from the
            colour camera, the registration given being the identity.
    """

    resolutions: tuple[tuple[int, int], ...] = ((480, 640), (480, 848))
    distance_m: tuple[float, float] = (0.5, 1.2)
    fov_deg: tuple[float, float] = (55.0, 75.0)
    shorter_side_m: tuple[float, float] = (0.3, 0.5)
    distractor: float = 0.5
    focal_error: float = 0.02
    registration_deg: float = 1.0

    def _check(self) -> None:
        if not self.resolutions or not all(isinstance(r, (tuple, list)) and len(r) == 2 and min(r) >= 64
                                           for r in self.resolutions):
            raise InputError(f"sensor.resolutions must be (height, width) pairs of at least 64 pixels, got {self.resolutions!r}")
        # from JSON the pairs come as lists: keep one form, so that equal settings compare equal
        object.__setattr__(self, "resolutions", tuple((int(h), int(w)) for h, w in self.resolutions))
        for name in ("distance_m", "fov_deg", "shorter_side_m"):
            lo, hi = getattr(self, name)
            if not (0 < lo <= hi):
                raise InputError(f"sensor.{name} must be a range 0 < low <= high, got {(lo, hi)}")
        if self.fov_deg[1] >= 170:
            raise InputError(f"sensor.fov_deg must stay below 170 degrees, got {self.fov_deg}")
        check_range("sensor.distractor", self.distractor, 0.0, 1.0)
        check_range("sensor.focal_error", self.focal_error, 0.0, 0.5)
        check_range("sensor.registration_deg", self.registration_deg, 0.0, 10.0)


def sensor_fields(height: int, width: int, num_verts: int) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """The stored fields of the prepared sensor observation (at the split's image size)."""
    return {
        "sensor_rgb": ((height, width, 3), np.dtype(np.uint8)),
        "sensor_depth": ((height, width), np.dtype(np.uint16)),
        "sensor_normals": ((height, width, 3), np.dtype(np.int8)),
        "sensor_mask": ((height, width), np.dtype(bool)),
        "sensor_verts": ((num_verts, 3), np.dtype(np.float32)),
        "sensor_intrinsics": ((3, 3), np.dtype(np.float32)),
        "sensor_world_to_camera": ((4, 4), np.dtype(np.float32)),
        "sensor_ok": ((), np.dtype(bool)),
    }


SENSOR_FIELDS = tuple(sensor_fields(8, 8, 1))


def truth_in_prepared_frame(view, obs) -> np.ndarray:
    """(V, 3) float64: a sensor view's true cloth vertices (metres, simulated world) in a prepared
    observation's frame (template units, the table frame the preparation found)."""
    w2c_m = view.world_to_camera
    truth_cam = view.cloth_verts @ w2c_m[:3, :3].T + w2c_m[:3, 3]
    w2c = obs.camera.world_to_camera[0].double().numpy()
    return (truth_cam / view.metres_per_unit - w2c[:3, 3]) @ w2c[:3, :3]


def _rotation(axis: np.ndarray, degrees: float) -> np.ndarray:
    import cv2

    n = np.linalg.norm(axis)
    return np.eye(3) if n < 1e-12 or degrees == 0 else cv2.Rodrigues(axis / n * math.radians(degrees))[0]


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(4, 4) world-to-camera of an OpenCV camera at ``eye`` looking at ``target``, image y down
    along the world's -z as far as possible."""
    z = target - eye
    z /= np.linalg.norm(z)
    up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.99 else np.array([0.0, 1.0, 0.0])
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    r = np.stack([x, y, z])
    w2c = np.eye(4)
    w2c[:3, :3], w2c[:3, 3] = r, -r @ eye
    return w2c


def sensor_sample(template, verts: np.ndarray, exact_camera, rng: np.random.Generator, sampling: SensorSampling, *,
                  size: tuple[int, int], depth_scale: float, num_verts: int, seed: int) -> dict[str, np.ndarray]:
    """The ``sensor_*`` fields of one sample.

    Args:
        template: the sample's cloth; verts: (V, 3) its simulated vertices (template units).
        exact_camera: the sample's exact camera (its viewing direction is kept).
        rng: the sample's sensor stream.
        size: the split's (height, width), the preparation's working size (square).
        depth_scale: the split's depth counts per template unit.
        num_verts: the stored vertex count (padding).

    Returns:
        the fields of :func:`sensor_fields`; ``sensor_ok`` False (the rest zeros) when the
        preparation found no cloth.
    """
    import torch

    from sft.camera import Camera
    from sft.rgbd.io import RGBD
    from sft.rgbd.prepare import prepare_rgbd
    from sft.rgbd.sensor import SensorModel, render_sensor_view

    h_img, w_img = (int(v) for v in sampling.resolutions[int(rng.integers(len(sampling.resolutions)))])
    distance = float(rng.uniform(*sampling.distance_m))
    fov = math.radians(float(rng.uniform(*sampling.fov_deg)))
    mpu = float(rng.uniform(*sampling.shorter_side_m)) / template.shorter_side
    distractor = bool(rng.random() < sampling.distractor)
    focal_off = float(rng.uniform(-sampling.focal_error, sampling.focal_error))
    turn_axis, turn_deg = np.array([*rng.normal(size=2), 0.0]), float(rng.uniform(0.0, sampling.registration_deg))
    layout_seed = int(rng.integers(2**31 - 1))

    # the exact camera's direction onto the cloth's centre, at the drawn distance, or farther where
    # the cloth would not fit in the view (its bounding sphere inside the narrower field of view)
    w2c0 = exact_camera.world_to_camera[0].double().numpy()
    forward = w2c0[2, :3]
    target = verts.mean(0).astype(np.float64)
    radius_m = float(np.linalg.norm(verts - target, axis=1).max()) * mpu
    half_fov = min(fov, 2.0 * math.atan(math.tan(fov / 2.0) * h_img / w_img)) / 2.0
    distance = max(distance, 1.05 * radius_m / math.sin(half_fov))
    eye = target - forward * distance / mpu
    w2c = _look_at(eye, target)
    f = (w_img / 2.0) / math.tan(fov / 2.0)
    k = torch.tensor([[f, 0.0, (w_img - 1) / 2.0], [0.0, f, (h_img - 1) / 2.0], [0.0, 0.0, 1.0]], dtype=torch.float32)
    cam = Camera(k, torch.from_numpy(w2c).float(), width=w_img, height=h_img)
    with warnings.catch_warnings():
        # A drawn box that cannot stand wholly in view is placed beside the cloth anyway: still a
        # distractor, not something to tell the user about once per sample.
        warnings.filterwarnings("ignore", message="no position beside the cloth puts the whole distractor")
        view = render_sensor_view(template, verts, cam, metres_per_unit=mpu, sensor=SensorModel(), distractor=distractor,
                                  seed=layout_seed)
        depth = view.depth.astype(np.float32) / view.depth_scale
        if turn_deg > 0:  # depth from a slightly turned camera, the registration given as the identity
            turn = _rotation(turn_axis, turn_deg)
            w2c_t = w2c.copy()
            w2c_t[:3, :3], w2c_t[:3, 3] = turn @ w2c[:3, :3], turn @ w2c[:3, 3]
            other = render_sensor_view(template, verts, Camera(k, torch.from_numpy(w2c_t).float(), width=w_img, height=h_img),
                                       metres_per_unit=mpu, sensor=SensorModel(), distractor=distractor, seed=layout_seed)
            depth = other.depth.astype(np.float32) / other.depth_scale
    given = k.clone()
    given[0, 0] *= 1.0 + focal_off
    given[1, 1] *= 1.0 + focal_off
    frame = RGBD(rgb=view.rgb, depth=depth, camera=Camera(given, None, width=w_img, height=h_img))
    height, width = size
    out = {name: np.zeros(shape, dtype) for name, (shape, dtype) in sensor_fields(height, width, num_verts).items()}
    try:
        prepared = prepare_rgbd(frame, template, metres_per_unit=mpu, working_size=int(height), seed=seed)
    except InputError:
        return out
    obs = prepared.observation
    truth = truth_in_prepared_frame(view, obs)
    d = obs.depth[0].double().numpy() * depth_scale
    if d.max() > np.iinfo(np.uint16).max:
        return out
    out.update(
        sensor_rgb=(obs.rgb.permute(1, 2, 0).numpy() * 255.0 + 0.5).clip(0, 255).astype(np.uint8),
        sensor_depth=np.round(d).astype(np.uint16),
        sensor_normals=np.round(obs.normals.permute(1, 2, 0).numpy() * 127.0).astype(np.int8),
        sensor_mask=obs.mask[0].numpy(),
        sensor_intrinsics=obs.camera.intrinsics[0].numpy().astype(np.float32),
        sensor_world_to_camera=obs.camera.world_to_camera[0].numpy().astype(np.float32),
        sensor_ok=np.bool_(True),
    )
    out["sensor_verts"][: len(truth)] = truth.astype(np.float32)
    return out
