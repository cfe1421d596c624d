"""Nose candidates on the symmetry-plane profile and the 2-D profile fit (orient steps 4, 6).

A nose tip is a local maximum of the distance to the centre of mass along the profile,
between two minima (bridge and base) whose triangle matches a human nose; the fit of the
whole profile to the template's profile then fixes the in-plane rotation and the scale,
because the whole profile is a more robust size than any one feature.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.signal import find_peaks
from scipy.spatial import cKDTree


# ------------------------------------------------------------------ nose candidates
def _cyclic_extrema(r, prominence, closed):
    n = len(r)
    if closed:
        rr = np.concatenate([r, r, r])
        mx, _ = find_peaks(rr, prominence=prominence)
        mn, _ = find_peaks(-rr, prominence=prominence)
        mx = mx[(mx >= n) & (mx < 2 * n)] - n
        mn = mn[(mn >= n) & (mn < 2 * n)] - n
    else:
        mx, _ = find_peaks(r, prominence=prominence)
        mn, _ = find_peaks(-r, prominence=prominence)
    return np.sort(mx), np.sort(mn)


# expected nose triangle in units of the bounding-box diagonal (HM08 + ICT heads), and a
# log-tolerance: a factor of `tol` off costs one unit of score
_NOSE = {"fwd_bridge": 0.055, "fwd_base": 0.04, "up_bridge": 0.11, "down_base": 0.04}
_NOSE_TOL = np.log(2.5)


def _score_candidates(P2, closed, c2, diag, *, prominence_rel=0.004, smooth_rel=0.003,
                      length=None):
    """Score the local maxima of |p - c| along the profile as nose tips.

    ``P2`` (k, 2) profile in plane coordinates, ``c2`` (2,) centre of mass.
    Returns a list of dicts (best first).
    """
    k = len(P2)
    r = np.linalg.norm(P2 - c2, axis=1)
    ds = (length or 1.0) / k
    sig = max(smooth_rel * diag / ds, 0.5)
    rs = gaussian_filter1d(r, sig, mode="wrap" if closed else "nearest")
    mx, mn = _cyclic_extrema(rs, prominence_rel * diag, closed)
    out = []
    if len(mn) == 0:
        return out
    for i in mx:
        if closed:
            fwd = (mn - i) % k
            j1 = mn[np.argmin(np.where(fwd > 0, fwd, k))]
            j2 = mn[np.argmin(np.where((i - mn) % k > 0, (i - mn) % k, k))]
        else:
            right, left = mn[mn > i], mn[mn < i]
            if not len(right) or not len(left):
                continue
            j1, j2 = right[0], left[-1]
        if j1 == j2:
            continue
        tip = P2[i]
        x = (tip - c2) / (np.linalg.norm(tip - c2) + 1e-300)
        A, B = P2[j1], P2[j2]
        # bridge = the farther minimum (nasion ~2-3x farther from the tip than subnasale)
        if np.linalg.norm(A - tip) >= np.linalg.norm(B - tip):
            jb, ja = j1, j2
        else:
            jb, ja = j2, j1
        Bp, Ap = P2[jb], P2[ja]
        y = np.array([-x[1], x[0]])
        if (Bp - tip) @ y < 0:
            y = -y
        f = {"fwd_bridge": (tip - Bp) @ x / diag, "fwd_base": (tip - Ap) @ x / diag,
             "up_bridge": (Bp - tip) @ y / diag, "down_base": (tip - Ap) @ y / diag}
        vb, va = Bp - tip, Ap - tip
        ang = np.degrees(np.arccos(np.clip(vb @ va / (np.linalg.norm(vb) * np.linalg.norm(va)
                                                      + 1e-300), -1, 1)))
        if min(f.values()) <= 0:
            score = -np.inf
        else:
            score = -sum((np.log(f[q] / _NOSE[q]) / _NOSE_TOL) ** 2 for q in _NOSE)
            score -= ((ang - 80.0) / 35.0) ** 2
        out.append({"i": int(i), "bridge": int(jb), "base": int(ja), "score": float(score),
                    "angle_deg": float(ang), "y": y, **{q: float(v) for q, v in f.items()}})
    out.sort(key=lambda d: -d["score"])
    return out


# ------------------------------------------------------------------ 2-D similarity ICP
def _closest_on_polyline(Q, R, tree):
    """Closest points on the open polyline ``R`` (k, 2) for points ``Q``."""
    _, j = tree.query(Q)
    best = R[j].copy()
    bd = np.linalg.norm(Q - best, axis=1)
    for off in (-1, 0):
        a = np.clip(j + off, 0, len(R) - 2)
        A, B = R[a], R[a + 1]
        AB = B - A
        t = np.clip(((Q - A) * AB).sum(1) / ((AB * AB).sum(1) + 1e-300), 0, 1)
        C = A + t[:, None] * AB
        dc = np.linalg.norm(Q - C, axis=1)
        m = dc < bd
        best[m], bd[m] = C[m], dc[m]
    return best, bd


def _umeyama2(X, Y):
    """Similarity (s, R, t) minimising |s R X + t - Y|²; X, Y (k, 2)."""
    mx, my = X.mean(0), Y.mean(0)
    Xc, Yc = X - mx, Y - my
    S = Yc.T @ Xc / len(X)
    U, D, Wt = np.linalg.svd(S)
    E = np.eye(2)
    if np.linalg.det(U @ Wt) < 0:
        E[1, 1] = -1
    R = U @ E @ Wt
    s = np.trace(np.diag(D) @ E) / ((Xc ** 2).sum() / len(X))
    return s, R, my - s * R @ mx


def _profile_icp(Pt, R2, s0, rot0, t0, *, iters=40, keep=0.8):
    """Fit the target profile ``Pt`` (k, 2) onto the reference polyline ``R2``.

    Pairs are taken both ways (target -> reference and reference -> target) so the
    scale cannot collapse; the worst ``1 - keep`` of each direction are dropped."""
    tree_r = cKDTree(R2)
    s, Rm, t = s0, rot0, t0
    for _ in range(iters):
        X = s * Pt @ Rm.T + t
        tree_t = cKDTree(X)
        C1, d1 = _closest_on_polyline(X, R2, tree_r)
        d2, j2 = tree_t.query(R2)
        k1 = d1 <= np.quantile(d1, keep)
        k2 = d2 <= np.quantile(d2, keep)
        src = np.vstack([Pt[k1], Pt[j2[k2]]])
        dst = np.vstack([C1[k1], R2[k2]])
        s_new, R_new, t_new = _umeyama2(src, dst)
        done = abs(s_new / s - 1) < 1e-7 and np.abs(R_new - Rm).max() < 1e-8
        s, Rm, t = s_new, R_new, t_new
        if done:
            break
    X = s * Pt @ Rm.T + t
    _, d1 = _closest_on_polyline(X, R2, tree_r)
    return s, Rm, t, float(np.median(d1))




# ------------------------------------------------------------------ reference fit
def _rot2(a):
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def _fit_reference(Q2, ref, starts=(0.0,)):
    """Profile ``Q2`` (k, 2) in a nose frame (tip at 0, X toward the tip from the centroid)
    fitted to the reference: (s, R (2, 2), t (2,), median residual in canonical metres)."""
    R2 = ref["P"]
    a_ref = np.arctan2(*(ref["nose_tip"] - ref["centroid"])[::-1])
    s0 = (np.linalg.norm(R2 - ref["nose_tip"], axis=1).max()
          / max(np.linalg.norm(Q2, axis=1).max(), 1e-300))
    fits = [_profile_icp(Q2, R2, s0, _rot2(a_ref + np.radians(da)), ref["nose_tip"].copy())
            for da in starts]  # multi-start: ICP has local minima in rotation
    return min(fits, key=lambda f: f[3])
