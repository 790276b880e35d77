"""Synthetic training and benchmark data: generation, storage, quality report and access."""

from sft.data.dataset import ClothDataset, SplitData, export_sample, export_sequence, load_split
from sft.data.generate import SPLITS, generate_split, parse_shard
from sft.render.cameras import CameraSampling, sample_camera

__all__ = [
    "SPLITS", "CameraSampling", "ClothDataset", "SplitData", "export_sample", "export_sequence", "generate_split", "load_split",
    "parse_shard", "sample_camera",
]
