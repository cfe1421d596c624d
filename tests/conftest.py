"""Tiny meshes made in code, shared by every step's tests.

Every fixture returns ``(V, F)`` with ``V : (n, 3) float64`` and ``F : (m, 3) int64``,
outward-oriented and closed unless the name says otherwise.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh


def _vf(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    return (np.ascontiguousarray(mesh.vertices, dtype=np.float64),
            np.ascontiguousarray(mesh.faces, dtype=np.int64))


def make_icosphere(subdivisions: int = 2, radius: float = 1.0, center=(0.0, 0.0, 0.0)):
    """Icosphere ``(V, F)`` (outward faces), centred at ``center``."""
    V, F = _vf(trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius))
    return V + np.asarray(center, dtype=np.float64), F


@pytest.fixture
def tetrahedron():
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float64)
    F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], dtype=np.int64)
    return V, F


@pytest.fixture
def octahedron():
    V = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]],
                 dtype=np.float64)
    F = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4],
                  [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]], dtype=np.int64)
    return V, F


@pytest.fixture
def cube():
    return _vf(trimesh.creation.box(extents=(1.0, 1.0, 1.0)))


@pytest.fixture
def icosphere():
    """Unit icosphere, 2 subdivisions (162 vertices, 320 faces)."""
    return make_icosphere(2)


@pytest.fixture
def icosphere3():
    """Unit icosphere, 3 subdivisions (642 vertices, 1280 faces)."""
    return make_icosphere(3)


@pytest.fixture
def make_sphere():
    """Factory fixture: ``make_sphere(subdivisions=2, radius=1.0, center=(0, 0, 0))``."""
    return make_icosphere


@pytest.fixture(scope="session")
def face_models(sources_dir):
    """The face prior's two models from the pinned mediapipe wheel (tasks/faceprior)."""
    from anatomorph.tasks.faceprior import models

    return models.load_models(sources_dir)


@pytest.fixture(scope="session")
def face_heads(sources_dir):
    """Two generated HM08 heads for the face prior: the neutral one in metres and a
    random one in a random pose, unit and scale."""
    from anatomorph.tasks.heads.core import NEUTRAL_SPEC, load_head_data, make_head, random_spec
    from anatomorph.tasks.sources.core import acquire

    data = load_head_data(acquire("anny", sources_dir))
    return [make_head(data, NEUTRAL_SPEC), make_head(data, random_spec(901, modifiers=data.modifiers))]
