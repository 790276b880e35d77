"""A benchmark sample as a depth camera sees it: the ``sensor`` protocol's observations.

:func:`sensor_observation` renders one sample of a split through the simulated sensor
(:func:`sft.rgbd.sensor.render_sensor_view`: depth noise and quantisation, grazing-angle holes,
flying pixels, colour noise, a table and a box beside the cloth) with a real camera's resolution,
then hands the frame to the raw-camera path (:func:`sft.rgbd.prepare.prepare_rgbd`: cleaning, the
registration and focal checks, table plane, cloth mask, table frame, crop) with the scale known.
The methods see the prepared observation; the truth is moved into its frame (the table frame the
preparation found), so every error is the camera-frame error.
"""

from __future__ import annotations

from dataclasses import asdict

import numpy as np
import torch

from sft.data.sensor import SensorProtocol, sensor_camera
from sft.errors import InputError

__all__ = ["SensorProtocol", "sensor_camera", "sensor_observation"]


def sensor_observation(split, index: int, sensor: SensorProtocol | dict):
    """``(observation, truth, info)`` of sample ``index`` through the sensor and the raw-camera path.

    Args:
        split: a :class:`~sft.data.SplitData`.
        sensor: a :class:`SensorProtocol` (or its dict).

    Returns:
        the prepared :class:`~sft.Observation` (template units, the table frame found), the (V, 3)
        true vertices in that frame, and the preparation's ``info``.

    Raises:
        InputError: the preparation found no cloth (the sample counts as a failure).
    """
    from sft.data.sensor import truth_in_prepared_frame
    from sft.rgbd.io import RGBD
    from sft.rgbd.prepare import prepare_rgbd
    from sft.rgbd.sensor import SensorModel, render_sensor_view

    cfg = sensor if isinstance(sensor, SensorProtocol) else SensorProtocol.from_dict(sensor)
    template = split.template_at(index)
    camera = sensor_camera(split.camera(index), cfg.width, cfg.height)
    model = SensorModel() if cfg.noise else SensorModel(noise_at_1m=0.0, grazing_cos=0.0, flying_pixels=0.0, missing=0.0,
                                                        rgb_noise=0.0)
    view = render_sensor_view(template, split.verts(index), camera, metres_per_unit=cfg.metres_per_unit, sensor=model,
                              distractor=cfg.distractor, seed=index)
    from sft.camera import Camera

    frame = RGBD(rgb=view.rgb, depth=view.depth.astype(np.float32) / view.depth_scale,
                 camera=Camera(torch.from_numpy(view.intrinsics).float(), None, width=cfg.width, height=cfg.height))
    prepared = prepare_rgbd(frame, template, metres_per_unit=cfg.metres_per_unit, seed=index)
    obs = prepared.observation
    truth = truth_in_prepared_frame(view, obs)
    if not np.isfinite(truth).all():
        raise InputError("the prepared frame's pose is not finite")
    return obs, torch.from_numpy(truth).float(), {"sensor": asdict(cfg), "preparation": prepared.info}
