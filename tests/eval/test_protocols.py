"""The benchmark protocols: what each one's data are, and that the old ones record what they did."""

from __future__ import annotations

import numpy as np
import pytest

from sft.data import load_split
from sft.eval.protocols import PROTOCOLS, get_protocol, protocol_data
from sft.family import ClothFamily


def test_the_first_protocols_record_what_they_always_did():
    assert get_protocol("paper").to_dict() == {"name": "paper", "description": PROTOCOLS["paper"].description,
                                               "count": 1000, "preset": "paper", "texture": "textured", "seed": 0,
                                               "split": "test", "image_size": 128}


def test_aspect_is_outside_the_training_family():
    aspect = ClothFamily.from_dict(get_protocol("aspect").family)
    assert set(aspect.aspects) == {1.3, 2.2}
    assert not any(ClothFamily().covers_aspect(a) for a in aspect.aspects)


@pytest.mark.parametrize("name", ["square", "aspect"])
def test_protocol_data(name, tmp_path):
    proto = get_protocol(name)
    split = load_split(protocol_data(proto, tmp_path, limit=1, workers=1, progress=False), allow_incomplete=True)
    template = split.template_at(0)
    if name == "square":
        assert proto.depth_only and template.grid_shape == (21, 21) and template.size == pytest.approx((0.3, 0.3))
        assert template.is_plain and template.symmetries().shape[0] == 8
        # seen from above: the optical axis points down
        assert float(split.camera(0).world_to_camera[0, 2, 2]) < -0.99
    else:
        assert split.is_family and round(split.cloth(0).aspect, 6) in (1.3, 2.2)
        assert template.symmetries().shape[0] == 1
    assert np.asarray(split[0]["mask"]).sum() > 100
