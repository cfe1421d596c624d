"""Geometry primitives shared by several steps: one home, so a step's cache key covers the
code it runs and no step imports another step's private helpers.

Pure functions: arrays in, arrays out.
"""

from __future__ import annotations

import numpy as np

__all__ = ["closest_on_mesh", "barycentric"]


def closest_on_mesh(V: np.ndarray, F: np.ndarray, P: np.ndarray):
    """(distance, face, closest point, barycentric) of points ``P`` on (V, F)."""
    import igl

    P = np.ascontiguousarray(np.asarray(P, np.float64).reshape(-1, 3))
    d2, fi, C = igl.point_mesh_squared_distance(P, np.ascontiguousarray(V, np.float64),
                                                np.ascontiguousarray(F, np.int64))
    fi = np.asarray(fi, np.int64)
    C = np.asarray(C, np.float64)
    return np.sqrt(np.maximum(d2, 0.0)), fi, C, barycentric(V[F[fi]], C)


def barycentric(Tri: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Barycentric coordinates of ``P`` (m, 3) in triangles ``Tri`` (m, 3, 3)."""
    a, b, c = Tri[:, 0], Tri[:, 1], Tri[:, 2]
    v0, v1, v2 = b - a, c - a, P - a
    d00 = np.einsum("ij,ij->i", v0, v0)
    d01 = np.einsum("ij,ij->i", v0, v1)
    d11 = np.einsum("ij,ij->i", v1, v1)
    d20 = np.einsum("ij,ij->i", v2, v0)
    d21 = np.einsum("ij,ij->i", v2, v1)
    den = d00 * d11 - d01 * d01
    den = np.where(np.abs(den) > 1e-300, den, 1.0)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    B = np.stack([1.0 - v - w, v, w], axis=1)
    return np.clip(B, 0.0, 1.0) / np.clip(B, 0.0, 1.0).sum(1, keepdims=True).clip(1e-300)


