"""Correspondences between an observation and a template's surface (:class:`Matches`), shared by
the classical estimates, the refinement's landmark and flow terms and the pipeline."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

__all__ = ["Matches", "barycentric_matrix"]


def barycentric_matrix(corners: np.ndarray, bary: np.ndarray, num_verts: int):
    """(N, V) sparse rows mapping vertex positions to N surface points: row n holds ``bary[n]`` at
    the columns ``corners[n]`` (the (N, 3) vertex ids of each point's face)."""
    import scipy.sparse as sp

    n = len(bary)
    return sp.csr_matrix((np.asarray(bary, np.float64).reshape(-1), (np.repeat(np.arange(n), 3), np.asarray(corners).reshape(-1))),
                         shape=(n, num_verts))


@dataclass(frozen=True)
class Matches:
    """M correspondences between the observation and the template surface.

    Attributes:
        pixels: (M, 2) observed pixel positions (x, y), float64.
        faces: (M,) template face index of each match.
        bary: (M, 3) barycentric coordinates in that face.
        points: (M, 3) world points from the observed depth; NaN where the depth is invalid.
        mirrored: (M,) True where the match came from the mirrored texture (the cloth's back).
        counts: how many survived each stage (keypoints, ratio test, on the surface, geometric check).
        from_colour: whether the matches were found in the colour image (texture matches, optical
            flow); False for correspondences made without colour (a dense network's from depth and
            normals). The refinement of a depth-only observation leaves colour matches out.
    """

    pixels: np.ndarray
    faces: np.ndarray
    bary: np.ndarray
    points: np.ndarray
    mirrored: np.ndarray
    counts: dict = field(default_factory=dict)
    from_colour: bool = True

    def __len__(self) -> int:
        return int(self.pixels.shape[0])

    @property
    def has_depth(self) -> np.ndarray:
        """(M,) bool, True where ``points`` is valid."""
        return np.isfinite(self.points).all(axis=1)

    def surface_points(self, verts: torch.Tensor | np.ndarray, faces: torch.Tensor | np.ndarray) -> np.ndarray:
        """(M, 3) positions of the matched surface points on a mesh with these vertices."""
        v, f = np.asarray(verts, dtype=np.float64), np.asarray(faces)
        return np.einsum("mk,mkd->md", self.bary, v[f[self.faces]])

    def barycentric_matrix(self, faces: torch.Tensor | np.ndarray, num_verts: int):
        """(M, V) sparse matrix taking vertex positions to the matched surface points."""
        return barycentric_matrix(np.asarray(faces)[self.faces], self.bary, num_verts)

    def subset(self, keep: np.ndarray) -> Matches:
        return Matches(self.pixels[keep], self.faces[keep], self.bary[keep], self.points[keep], self.mirrored[keep], dict(self.counts),
                       self.from_colour)
