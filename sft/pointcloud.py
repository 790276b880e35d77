"""The observed cloth as a point cloud, by Open3D's tensor API.

Depth inside the mask is back-projected with the observation's intrinsics and ``world_to_camera``
(Open3D's "extrinsics"), statistical outliers are removed (flying pixels at the cloth's edge) and
normals are estimated and turned towards the camera. The same points serve the ICP baselines and
the refinement's Chamfer term.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np
import torch

from sft._open3d import o3d
from sft.observation import Observation

__all__ = ["ObservedPoints", "observed_points"]


@dataclass(frozen=True)
class ObservedPoints:
    """Attributes: ``points`` (P, 3) world positions, ``normals`` (P, 3) unit, facing the camera."""

    points: torch.Tensor
    normals: torch.Tensor

    def __len__(self) -> int:
        return int(self.points.shape[0])


def observed_points(
    obs: Observation,
    *,
    use_mask: bool = True,
    remove_outliers: bool = True,
    nb_neighbors: int = 16,
    std_ratio: float = 2.5,
    normals: bool = True,
) -> ObservedPoints:
    """Back-project the observation's valid depth (inside its mask) to world points.

    Returns an empty (0, 3) cloud when no pixel has valid depth; callers decide what that means.
    Computed once per observation object and options (the placement and the refinement of one fit
    both ask): treat an observation's tensors as read-only once fitted. Each call returns tensors
    of its own.
    """
    key = (use_mask, remove_outliers, nb_neighbors, float(std_ratio), normals)
    cached = _CACHE.setdefault(obs, {})
    if key not in cached:
        if len(cached) >= 4:  # a few option sets per observation at most
            cached.clear()
        cached[key] = _observed_points(obs, use_mask=use_mask, remove_outliers=remove_outliers,
                                       nb_neighbors=nb_neighbors, std_ratio=std_ratio, normals=normals)
    found = cached[key]
    return ObservedPoints(found.points.clone(), found.normals.clone())


# Each observation's points, by observation object (frozen, compared by identity) and options.
_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _observed_points(obs: Observation, *, use_mask: bool, remove_outliers: bool, nb_neighbors: int, std_ratio: float,
                     normals: bool) -> ObservedPoints:
    """:func:`observed_points`, computed."""
    depth = obs.depth[0].detach().cpu().float()
    if use_mask:
        depth = depth * obs.mask[0].cpu()
    if not (depth > 0).any():
        empty = torch.zeros(0, 3)
        return ObservedPoints(empty, empty.clone())
    image = o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(depth.numpy())))
    intrinsics = o3d.core.Tensor(obs.camera.intrinsics[0].double().numpy())
    extrinsics = o3d.core.Tensor(obs.camera.world_to_camera[0].double().numpy())
    pcd = o3d.t.geometry.PointCloud.create_from_depth_image(
        image, intrinsics, extrinsics, depth_scale=1.0, depth_max=float(depth.max()) + 1.0
    )
    if remove_outliers and len(pcd.point.positions) > nb_neighbors:
        pcd, _ = pcd.remove_statistical_outliers(nb_neighbors=nb_neighbors, std_ratio=std_ratio)
    # Open3D's parallel back-projection returns the same points in an order that varies from run to
    # run (it depends on the thread schedule): sort them, so that callers that take
    # a seeded subset (the refinement's Chamfer term) get the same points every time.
    positions = pcd.point.positions.numpy()
    positions = np.ascontiguousarray(positions[np.lexsort(positions.T[::-1])])
    pcd = o3d.t.geometry.PointCloud(o3d.core.Tensor(positions))
    points = torch.from_numpy(positions.astype(np.float32))
    if normals and len(points) >= 3:
        pcd.estimate_normals(max_nn=16)
        pcd.orient_normals_towards_camera_location(o3d.core.Tensor(obs.camera.center[0].double().numpy()))
        n = torch.from_numpy(pcd.point.normals.numpy().astype(np.float32))
    else:
        n = torch.zeros_like(points)
    return ObservedPoints(points, n)
