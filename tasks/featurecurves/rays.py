"""The curves' front camera and the 2D image transfer (§7.2, Fig. 8): projection onto the
image plane, ray casting back onto a mesh, and moving the template's hard curves (eyelids)
to a target through the Poisson image system."""

from __future__ import annotations

import dataclasses

import numpy as np

from anatomorph.tasks.errors import MeshError

CAMERA_X = 1.0


# ----------------------------------------------------------------------------- camera / rays
def project(P, cam_x: float = CAMERA_X):
    """Perspective image coordinates from the camera at (cam_x, 0, 0) looking along -X:
    ``(u, v) = (z, y) / (cam_x - x)``."""
    P = np.atleast_2d(np.asarray(P, np.float64))
    w = cam_x - P[:, 0]
    return np.stack([P[:, 2] / w, P[:, 1] / w], 1)


def ray_dirs(uv, cam_x: float = CAMERA_X):
    uv = np.atleast_2d(uv)
    D = np.stack([-np.ones(len(uv)), uv[:, 1], uv[:, 0]], 1)
    return D / np.linalg.norm(D, axis=1, keepdims=True)


class RayCaster:
    """First hits of the rays from the camera at ``(cam_x, 0, 0)`` on a triangle mesh.

    Every ray starts at the camera, so a ray through image point ``uv`` can only hit a
    triangle whose projection contains ``uv``: triangles are bucketed by their projected
    bounding boxes on a uniform image grid, and only the (ray, triangle) pairs of the
    ray's bucket are tested (Möller-Trumbore), the nearest hit kept.
    """

    def __init__(self, V, F, keep=None, *, cam_x: float = CAMERA_X, cells: int = 256):
        self.V = np.asarray(V, np.float64)
        self.F = np.asarray(F, np.int64)
        self.cam = np.array([cam_x, 0.0, 0.0])
        sel = np.ones(len(self.F), bool) if keep is None else np.asarray(keep, bool).copy()
        sel &= (self.V[self.F][:, :, 0] < cam_x - 1e-9).all(1)
        self.fid = np.nonzero(sel)[0]
        if len(self.fid) == 0:
            raise MeshError("no triangles in front of the camera to cast rays on")
        T = self.V[self.F[self.fid]]
        self.A, self.E1, self.E2 = T[:, 0], T[:, 1] - T[:, 0], T[:, 2] - T[:, 0]
        UV = project(T.reshape(-1, 3), cam_x).reshape(-1, 3, 2)
        lo, hi = UV.min(1), UV.max(1)
        self.lo = lo.min(0)
        ext = np.maximum(hi.max(0) - self.lo, 1e-12)
        self.h = float(ext.max() / cells)
        self.n = np.ceil(ext / self.h).astype(np.int64) + 1
        c0 = np.floor((lo - self.lo) / self.h).astype(np.int64)
        c1 = np.floor((hi - self.lo) / self.h).astype(np.int64)
        cnt = (c1 - c0 + 1).prod(1)
        tri = np.repeat(np.arange(len(T)), cnt)
        loc = np.arange(len(tri)) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        w = (c1 - c0 + 1)[tri, 1]
        ci = c0[tri, 0] + loc // w
        cj = c0[tri, 1] + loc % w
        cell = ci * self.n[1] + cj
        order = np.argsort(cell, kind="stable")
        self.cell_tri = tri[order]
        self.start = np.searchsorted(cell[order], np.arange(self.n[0] * self.n[1] + 1))

    def cast(self, uv):
        """``face (k,)`` (-1 = miss) and ``point (k, 3)`` (NaN = miss) for image points ``uv (k, 2)``."""
        uv = np.atleast_2d(np.asarray(uv, np.float64))
        k = len(uv)
        face = np.full(k, -1, np.int64)
        pt = np.full((k, 3), np.nan)
        c = np.floor((uv - self.lo) / self.h).astype(np.int64)
        inside = np.isfinite(uv).all(1) & (c >= 0).all(1) & (c < self.n).all(1)
        rid = np.nonzero(inside)[0]
        if len(rid) == 0:
            return face, pt
        cell = c[rid, 0] * self.n[1] + c[rid, 1]
        cnt = self.start[cell + 1] - self.start[cell]
        ray = np.repeat(rid, cnt)
        loc = np.arange(len(ray)) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        tri = self.cell_tri[np.repeat(self.start[cell], cnt) + loc]
        d = ray_dirs(uv[ray], self.cam[0])
        P = np.cross(d, self.E2[tri])
        det = (self.E1[tri] * P).sum(1)
        ok = np.abs(det) > 1e-18
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        Tv = self.cam[None] - self.A[tri]
        u = (Tv * P).sum(1) * inv
        Q = np.cross(Tv, self.E1[tri])
        v = (d * Q).sum(1) * inv
        t = (self.E2[tri] * Q).sum(1) * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
        ray, tri, t, d = ray[hit], tri[hit], t[hit], d[hit]
        order = np.lexsort((tri, t, ray))
        ray, tri, t, d = ray[order], tri[order], t[order], d[order]
        first = np.r_[True, ray[1:] != ray[:-1]] if len(ray) else np.zeros(0, bool)
        face[ray[first]] = self.fid[tri[first]]
        pt[ray[first]] = self.cam[None] + t[first, None] * d[first]
        return face, pt


def cast_uv(caster: RayCaster, uv, cam_x: float = CAMERA_X):
    return caster.cast(uv)


# ----------------------------------------------------------------------------- 2D image transfer
def arc_resample_points(P, n):
    """``n`` points uniform in arc length along the polyline ``P (k, d)``."""
    P = np.asarray(P, np.float64)
    cum = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))]
    s = np.linspace(0.0, cum[-1], n)
    out = np.empty((n, P.shape[1]))
    for d in range(P.shape[1]):
        out[:, d] = np.interp(s, cum, P[:, d])
    return out


def eye_line(L, side, n=9):
    a = np.asarray(L[f"eye_inner_{side}"], np.float64)
    b = np.asarray(L[f"eye_outer_{side}"], np.float64)
    return a[None] + np.linspace(0, 1, n)[:, None] * (b - a)[None]


def correspondence_2d(curves3d: dict, L, names, counts, cam_x: float = CAMERA_X):
    """2D correspondence polylines ``{name: (counts[name], 2)}``: curves (3D points,
    uniform arc-length resampled) and the eye lines, projected."""
    out = {}
    for nm in names:
        if nm.startswith("eye_line_"):
            side = nm.rsplit("_", 1)[1]
            P = eye_line(L, side, int(counts[nm]))
        elif nm in curves3d:
            P = arc_resample_points(curves3d[nm], int(counts[nm]))
        else:
            continue
        out[nm] = project(P, cam_x)
    return out


def transfer_hard_curves(system, tpl_corr: dict, tgt_corr: dict, tpl_hard: dict, caster: RayCaster,
                         *, cam_x: float = CAMERA_X, grid=None, min_hit=0.6):
    """§7: displacements on the correspondence curves, two 2D Poisson solves, move the
    template's hard 2D curves, trace rays back onto the target.

    Parameters
    ----------
    system : ImageSystem built on ``[tpl_corr[k] for k in sorted order]`` (or ``None``:
        built here on the curves present in both, with ``grid = (origin, spacing, shape)``)
    tpl_corr, tgt_corr : {name: (p, 2)} template / target correspondence polylines
    tpl_hard : {name: (q, 2)} template hard curves in the image
    Returns ``({name: (P (k,3), face (k,), hit_frac, uv_target (q,2))}, warnings)``.
    """
    from anatomorph.tasks.poisson import image2d
    names = [k for k in tpl_corr if k in tgt_corr]
    if system is None:
        origin, h, shape = grid
        system = image2d.build_image_system([tpl_corr[k] for k in names], origin=origin, spacing=h,
                                            shape=shape)
    D = np.vstack([tgt_corr[k] - tpl_corr[k] for k in names])
    U = image2d.solve(system, D)
    res, warn = {}, {}
    for nm, uv in tpl_hard.items():
        d = image2d.interpolate(system, U, uv)
        uv2 = uv + d
        ok = np.isfinite(uv2).all(1)
        fc, pt = cast_uv(caster, uv2[ok], cam_x)
        hit = fc >= 0
        frac = float(hit.sum()) / len(uv)
        if frac < min_hit or hit.sum() < 2:
            warn[nm] = f"only {100 * frac:.0f}% of its rays hit the target"
            continue
        res[nm] = (pt[hit], fc[hit], frac, uv2)
    return res, warn


def image_grid(polylines, *, spacing: float, margin: float):
    Q = np.vstack(list(polylines))
    lo = Q.min(0) - margin
    hi = Q.max(0) + margin
    shape = np.ceil((hi - lo) / spacing).astype(np.int64) + 1
    return lo, float(spacing), shape
