"""Differentiable, batched mesh and point-set geometry for shape-from-template.

Glossary of shapes: B batch, V vertices, F faces, E edges, N/M/P points. Vertex positions are
(B, V, 3) float tensors; the topology (faces (F, 3), edges (E, 2)) is one integer tensor shared by
the batch. Every op takes device and dtype from its inputs.
"""

from __future__ import annotations

from .chamfer import ChamferResult, chamfer_distance
from .curvature import RQCurvature, rq_curvature
from .laplacian import cotangent_laplacian, laplacian_smoothing, neighbor_distance, uniform_laplacian
from .mesh import edge_lengths, edge_stretch, mesh_edges, vertex_neighbors
from .metric import metric_tensor
from .normals import face_areas, face_normals, vertex_normals

__all__ = [
    "mesh_edges",
    "vertex_neighbors",
    "edge_lengths",
    "edge_stretch",
    "face_normals",
    "face_areas",
    "vertex_normals",
    "metric_tensor",
    "RQCurvature",
    "rq_curvature",
    "uniform_laplacian",
    "cotangent_laplacian",
    "laplacian_smoothing",
    "neighbor_distance",
    "ChamferResult",
    "chamfer_distance",
]
