"""Procedural shapes and poses for development sets and tests (bench/devset.py, tests):
random similarity poses in any unit, and meshes that are not humanoid heads (four-legged
bodies, animal heads) made as smooth unions of ellipsoids and capsules.

Pure functions (arrays in, arrays out); no step imports this module, so it is in no
step's cache key.
"""

from __future__ import annotations

import math

import numpy as np

from anatomorph.tasks.heads.core import _random_rotation

__all__ = ["POSE_UNITS", "random_pose", "ellipsoid_sdf_union", "sdf_mesh", "animal_shape",
           "animal_head_shape"]

#: units a random pose draws from (target units per metre)
POSE_UNITS = {"m": 1.0, "cm": 100.0, "mm": 1000.0, "inch": 1000.0 / 25.4}


def random_pose(rng: np.random.Generator, unit: str | None = None, scale_range=(0.5, 2.0)):
    """(T (4, 4) canonical -> target, description). ``unit``: a :data:`POSE_UNITS` name, or
    ``"odd"`` (an arbitrary factor 0.02..500); default: drawn from m / cm / mm / inch / odd."""
    R = _random_rotation(rng)
    if unit is None:
        unit = str(rng.choice(list(POSE_UNITS) + ["odd"]))
    if unit == "odd":
        u = float(math.exp(rng.uniform(math.log(0.02), math.log(500.0))))
    else:
        u = POSE_UNITS[unit]
    s = u * float(math.exp(rng.uniform(math.log(scale_range[0]), math.log(scale_range[1]))))
    T = np.eye(4)
    T[:3, :3] = s * R
    T[:3, 3] = rng.uniform(-1, 1, 3) * 0.3 * s
    return T, f"{unit} x{s / u:.3g}" if unit != "odd" else f"odd factor {s:.4g}"


def animal_head_shape(rng):
    """An animal head (metres): cranium, a long snout, two ears, eye bumps, a neck stump."""
    c = rng.uniform(0.07, 0.1)  # cranium radius
    sn = c * rng.uniform(1.4, 2.2)  # snout length
    prims = [("ell", [0, 0, 0], [c * 1.1, c * 0.9, c * 0.85]),
             ("cap", [c * 0.5, -c * 0.25, 0], [c * 0.5 + sn, -c * 0.45, 0], c * rng.uniform(0.35, 0.5)),
             ("cap", [-c * 0.3, -c * 0.4, 0], [-c * 1.2, -c * 1.8, 0], c * 0.55)]
    for sz in (-1, 1):
        prims.append(("cap", [-c * 0.2, c * 0.6, sz * c * 0.45], [-c * 0.5, c * 1.5, sz * c * 0.8], c * 0.15))
        prims.append(("ell", [c * 0.75, c * 0.15, sz * c * 0.45], [c * 0.2, c * 0.15, c * 0.15]))
    return sdf_mesh(prims, res=c / 22, k=c * 0.2)


def ellipsoid_sdf_union(P, prims, k=0.02):
    """Smooth union (polynomial smooth-min, blend ``k``) of capsules / ellipsoids."""
    d = None
    for kind, *a in prims:
        if kind == "ell":
            c, r = np.asarray(a[0]), np.asarray(a[1])
            q = (P - c) / r
            di = (np.linalg.norm(q, axis=1) - 1.0) * r.min()
        else:  # capsule a -> b radius
            pa, pb, rad = np.asarray(a[0]), np.asarray(a[1]), a[2]
            ba = pb - pa
            h = np.clip(((P - pa) @ ba) / (ba @ ba), 0, 1)
            di = np.linalg.norm(P - pa - h[:, None] * ba, axis=1) - rad
        if d is None:
            d = di
        else:
            h = np.clip(0.5 + 0.5 * (di - d) / k, 0, 1)
            d = di * (1 - h) + d * h - k * h * (1 - h)
    return d


def sdf_mesh(prims, res=0.012, k=0.03):
    from skimage.measure import marching_cubes

    box = []
    for kind, *a in prims:
        if kind == "ell":
            box += [np.asarray(a[0]) - a[1], np.asarray(a[0]) + a[1]]
        else:
            box += [np.asarray(a[0]) - a[2], np.asarray(a[0]) + a[2], np.asarray(a[1]) - a[2],
                    np.asarray(a[1]) + a[2]]
    lo = np.min(box, 0) - k - 3 * res
    hi = np.max(box, 0) + k + 3 * res
    axes = [np.arange(lo[i], hi[i], res) for i in range(3)]
    G = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    d = ellipsoid_sdf_union(G, prims, k).reshape(len(axes[0]), len(axes[1]), len(axes[2]))
    V, F, _, _ = marching_cubes(d, 0.0, spacing=(res, res, res))
    return V + lo, F[:, ::-1].astype(np.int64)


def animal_shape(rng):
    """A four-legged animal-like body (metres): trunk, 4 legs, neck, head, snout, ears, tail."""
    L = rng.uniform(0.5, 0.9)  # trunk length
    H = rng.uniform(0.35, 0.6)  # leg length
    r = L * rng.uniform(0.22, 0.3)
    y0 = H + r * 0.6
    prims = [("ell", [0, y0, 0], [L / 2, r, r * 0.85])]
    for sx in (-1, 1):
        for sz in (-1, 1):
            top = [sx * L * 0.35, y0 - r * 0.3, sz * r * 0.5]
            prims.append(("cap", top, [top[0] + rng.uniform(-0.03, 0.03), 0.03, top[2]], r * 0.22))
    nk = [L / 2 + r * 0.4, y0 + r * rng.uniform(0.8, 1.4), 0]
    prims.append(("cap", [L * 0.4, y0 + r * 0.3, 0], nk, r * 0.35))
    hr = r * rng.uniform(0.55, 0.75)
    prims.append(("ell", nk, [hr * 1.1, hr * 0.8, hr * 0.7]))
    prims.append(("cap", nk, [nk[0] + hr * 1.4, nk[1] - hr * 0.4, 0], hr * 0.4))
    for sz in (-1, 1):
        prims.append(("cap", [nk[0] - hr * 0.3, nk[1] + hr * 0.5, sz * hr * 0.4],
                      [nk[0] - hr * 0.6, nk[1] + hr * 1.1, sz * hr * 0.8], hr * 0.12))
    prims.append(("cap", [-L / 2, y0 + r * 0.2, 0], [-L / 2 - L * 0.35, y0 - r * 0.5, 0], r * 0.08))
    return sdf_mesh(prims, res=L / 60, k=r * 0.25)
