"""Landmark rules on the surface: eye corners (curvature loops, or the rim of a filled
eye opening), mouth corners (curvature, moved onto the lips a front camera sees) and the
alar points. Each writes its landmarks into the ``out`` dict of the driver."""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter1d

from anatomorph.tasks.target.landmarks.landmark import _lm
from anatomorph.tasks.target.landmarks.profile import _chain, _section_segments


EYE_TOP_FRACTION = 0.10  #: eye corners: top 10 % of |k1|+|k2| on the front (paper)


#: eye box at the nose bridge, fractions of the head box (dx, dy, dz) = (depth, height,
#: width): rear extent, bottom extent, half width; top / front extents below.
EYE_BOX = dict(rear=0.10, front=0.04, bottom=0.08, top=0.05, half_width=0.30, inner=0.04,
               band=0.35, rear_weight=3.0)


MOUTH_Z_FRACTION = 0.5   #: mouth box: from the inner eye this far toward the outer eye


MOUTH_PERCENTILE = 95.0  #: mouth corners: curvature above this percentile of the front


#: *mouth corners: move the corner vertex forward onto the visible lip surface (the
#: high-curvature vertices reach into the mouth slit, 3-5 mm behind the lips' corner)
MOUTH_TO_FRONT = True


def _front_hit(V, F, p):
    """*The first surface point hit by the ray from far in front (+X) toward ``p`` along
    -X (the visible surface at p's height and depth), or None."""
    A, B, C = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    y, z = p[1], p[2]
    # barycentric coordinates in the (y, z) projection
    d = (B[:, 1] - A[:, 1]) * (C[:, 2] - A[:, 2]) - (C[:, 1] - A[:, 1]) * (B[:, 2] - A[:, 2])
    with np.errstate(divide="ignore", invalid="ignore"):
        u = ((y - A[:, 1]) * (C[:, 2] - A[:, 2]) - (C[:, 1] - A[:, 1]) * (z - A[:, 2])) / d
        v = ((B[:, 1] - A[:, 1]) * (z - A[:, 2]) - (y - A[:, 1]) * (B[:, 2] - A[:, 2])) / d
        ok = (np.abs(d) > 1e-18) & (u >= 0) & (v >= 0) & (u + v <= 1)
    if not ok.any():
        return None
    x = A[ok, 0] + u[ok] * (B[ok, 0] - A[ok, 0]) + v[ok] * (C[ok, 0] - A[ok, 0])
    return np.array([x.max(), y, z])


def _mouth_corners(V, ks, front, tip, subn, chin, D, out, pct=None, frac0=None, ylip=None,
                   band=(0.012, 0.008), F=None):
    pct = MOUTH_PERCENTILE if pct is None else pct
    frac0 = MOUTH_Z_FRACTION if frac0 is None else frac0
    zi = 0.5 * (abs(out["eye_inner_left"].position[2]) + abs(out["eye_inner_right"].position[2]))
    zo = 0.5 * (abs(out["eye_outer_left"].position[2]) + abs(out["eye_outer_right"].position[2]))
    thr_m = np.percentile(ks[front], pct)
    ytop = subn[1] - 0.25 * (subn[1] - chin[1])
    ybot = chin[1] + 0.2 * (subn[1] - chin[1])
    if ylip is not None:  # *the lip line from the profile sets the box in Y
        ytop, ybot = ylip + band[1], ylip - band[0]
    mx0 = min(chin[0], tip[0]) - D[0] / 6.0
    mx1 = max(chin[0], tip[0]) + D[0] / 6.0
    mc = front[(ks[front] >= thr_m) & (V[front, 1] < ytop) & (V[front, 1] > ybot)
               & (V[front, 0] > mx0) & (V[front, 0] < mx1)]
    corners = {}
    for side, sgn in (("left", -1.0), ("right", 1.0)):
        name = f"mouth_corner_{side}"
        zz = sgn * V[mc, 2]
        frac = frac0
        found = None
        while frac <= 1.5 and found is None:
            zmax = zi + frac * (zo - zi)
            c = mc[(zz > 0.5 * zi) & (zz < zmax)]
            if len(c):
                zc = sgn * V[c, 2]
                close = c[zc > zc.max() - 0.001]
                found = close[np.argmin(V[close, 1])]
            frac += 0.1
        if found is not None:
            p = V[found]
            hit = _front_hit(V, F, p) if (MOUTH_TO_FRONT and F is not None) else None
            rule = "mouth box: outermost vertex above the curvature threshold"
            if hit is not None and 0.0 < hit[0] - p[0] < 0.01:
                p, found = hit, -1
                rule += ", moved forward onto the visible lip surface"
            out[name] = _lm(p, found, 0.7 if frac <= frac0 + 0.11 else 0.4, rule)
        else:
            g = np.array([0.5 * (subn[0] + chin[0]), subn[1] - 0.3 * (subn[1] - chin[1]),
                          sgn * 0.9 * zi])
            out[name] = _lm(g, -1, 0.1, "fallback: no high-curvature vertex in the mouth box")
        corners[side] = out[name].position
    return corners


FILL_EDGE_RATIO = 5.0   #: *fill face: longest edge > this x the shortest edge at its corners


FILL_MIN_EDGE = 0.004   #: *... and longer than this (canonical m)


FILL_EYE_MIN_WIDTH = 0.018    #: *a filled eye opening is at least this wide (m) ...


FILL_EYE_MIN_AREA = 8e-5      #: *... has at least this area seen from the front (m^2) ...


FILL_MIN_BOX_FRAC = 0.45     #: *... and its filled area covers this much of its box


def _fill_faces(V, F, ratio=FILL_EDGE_RATIO, min_edge=FILL_MIN_EDGE):
    """*Triangles that look like hole filling (no new vertices: long edges spanning an
    opening between vertices whose own edges are short). (m,) bool."""
    E = np.linalg.norm(V[F[:, [1, 2, 0]]] - V[F], axis=2)
    m_v = np.full(len(V), np.inf)
    for j in range(3):
        np.minimum.at(m_v, F[:, j], E[:, j])
        np.minimum.at(m_v, F[:, (j + 1) % 3], E[:, j])
    lmax = E.max(1)
    return (lmax > ratio * m_v[F].max(1)) & (lmax > min_edge)


def _fill_patches(V, F, mask):
    """Vertex sets of the vertex-connected components of the faces ``mask``."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    Fm = F[mask]
    if len(Fm) == 0:
        return []
    u, inv = np.unique(Fm, return_inverse=True)
    inv = inv.reshape(-1, 3)
    e = np.concatenate([inv[:, [0, 1]], inv[:, [1, 2]]])
    G = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(len(u), len(u)))
    _, lab = connected_components(G, directed=False)
    return [u[lab == c] for c in np.unique(lab)]


def _covers_centre(V, Fm, p):
    """*Whether the faces ``Fm`` touching vertex set ``p`` cover (seen from the front,
    (z, y)) the centre of the bounding box of ``p`` and most of the box: an opening
    closed by a filled disk (an open eye), not a sliver filled along a lid (a small gap
    between a lid and the eyeball is narrow and thin; an open eye is wide and tall)."""
    c = 0.5 * (V[p][:, [2, 1]].min(0) + V[p][:, [2, 1]].max(0))
    f = Fm[np.isin(Fm, p).all(1)]
    A, B, C = (V[f[:, k]][:, [2, 1]] for k in range(3))

    def cr(P, Q, R):
        return (Q[:, 0] - P[:, 0]) * (R[:, 1] - P[:, 1]) - (Q[:, 1] - P[:, 1]) * (R[:, 0] - P[:, 0])
    c1 = cr(A, B, np.broadcast_to(c, A.shape))
    c2 = cr(B, C, np.broadcast_to(c, A.shape))
    c3 = cr(C, A, np.broadcast_to(c, A.shape))
    inside = ((c1 >= 0) & (c2 >= 0) & (c3 >= 0)) | ((c1 <= 0) & (c2 <= 0) & (c3 <= 0))
    # ... and fill most of it (a lens-shaped opening fills ~2/3 of its box, a sliver along
    # a lid much less)
    area = 0.5 * np.abs(cr(A, B, C)).sum()
    box = np.prod(V[p][:, [2, 1]].max(0) - V[p][:, [2, 1]].min(0))
    return bool(inside.any()) and area >= max(FILL_MIN_BOX_FRAC * box, FILL_EYE_MIN_AREA)


def _eye_corners_from_fill(V, F, fill, bridge, D, out, box=None):
    """*An open eye closed by hole filling: the corners are the ends of the filled
    patch's rim along its principal direction (the curvature loop around such a patch is
    a broad band, the rim is exact)."""
    if not fill.any():
        return
    eb = EYE_BOX if box is None else box
    C = V[F].mean(1)
    x0, x1 = bridge[0] - 1.5 * eb["rear"] * D[0], bridge[0] + eb["front"] * D[0]
    y0, y1 = bridge[1] - 1.2 * eb["bottom"] * D[1], bridge[1] + eb["top"] * D[1]
    for side, sgn in (("left", -1.0), ("right", 1.0)):
        m = fill & (C[:, 0] > x0) & (C[:, 0] < x1) & (C[:, 1] > y0) & (C[:, 1] < y1) \
            & (sgn * C[:, 2] > 0.0) & (sgn * C[:, 2] < eb["half_width"] * D[2])
        pats = [p for p in _fill_patches(V, F, m) if np.ptp(V[p, 2]) > FILL_EYE_MIN_WIDTH
                and _covers_centre(V, F[m], p)]
        if not pats:
            continue
        R = max(pats, key=lambda p: np.ptp(V[p, 2]))
        Q = V[R][:, [2, 1]] * np.array([sgn, 1.0])
        Qc = Q - Q.mean(0)
        a = np.linalg.svd(Qc, full_matrices=False)[2][0]
        if a[0] < 0:
            a = -a
        t = Qc @ a
        for kind, j in (("inner", R[np.argmin(t)]), ("outer", R[np.argmax(t)])):
            p, rule = V[j], f"{side} eye opening (hole-filled patch): {kind} end of its rim"
            if kind in EYE_FILL_EXTEND:
                q = _lid_lines_meet(Qc, a, t, kind)
                if q is not None:
                    zy = (q + Q.mean(0)) * np.array([sgn, 1.0])
                    hit = _front_hit(V, F, np.array([V[j, 0], zy[1], zy[0]]))
                    if hit is not None and abs(hit[0] - V[j, 0]) < 0.01:
                        p, j = hit, -1
                        rule += ", extended to where its upper and lower lid lines meet"
            out[f"eye_{kind}_{side}"] = _lm(p, j, 0.8, rule)


#: *hole-filled eye openings: extend these ends of the rim to where the lid lines meet (a
#: scan's eye hole can stop short of the canthus at the inner end, by the caruncle)
EYE_FILL_EXTEND = ("inner",)


EYE_LID_FIT = 0.006     #: *... fitting the lid lines on the rim this far (m) from the end


EYE_LID_MAX_EXT = 0.005  #: *... and extending by at most this (m)


def _lid_lines_meet(Qc, a, t, kind):
    """*Where the lines fitted to the upper and the lower rim points near one end of an
    eye opening meet, (2,) in the centred (z, y) coordinates ``Qc``; None when that is not
    beyond the end (by at most ``EYE_LID_MAX_EXT``)."""
    sg = -1.0 if kind == "inner" else 1.0
    tt = sg * t                      # grows toward the end
    te = tt.max()
    b = np.array([-a[1], a[0]])
    u = Qc @ b
    near = tt > te - EYE_LID_FIT
    ue = u[np.argmax(tt)]
    lines = []
    for m in (near & (u > ue + 1e-4), near & (u < ue - 1e-4)):
        if m.sum() < 2 or np.ptp(tt[m]) < 1e-3:
            return None
        lines.append(np.polyfit(tt[m], u[m], 1))
    (k1, c1), (k2, c2) = lines
    if abs(k1 - k2) < 1e-6:
        return None
    ts = (c2 - c1) / (k1 - k2)
    if not (te < ts <= te + EYE_LID_MAX_EXT):
        return None
    return sg * ts * a + (k1 * ts + c1) * b


def _eye_corners(V, F, ks, front, normal, bridge, D, out, box=None):
    """*Eye corners from the eye-opening loop (see the module docstring)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    eb = EYE_BOX if box is None else box
    thr = np.quantile(ks[front], 1.0 - EYE_TOP_FRACTION)
    hot = np.zeros(len(V), bool)
    hot[front[ks[front] >= thr]] = True
    if normal is not None:
        hot &= np.nan_to_num(np.asarray(normal)[:, 0]) > 0.0
    x0, x1 = bridge[0] - eb["rear"] * D[0], bridge[0] + eb["front"] * D[0]
    y0, y1 = bridge[1] - eb["bottom"] * D[1], bridge[1] + eb["top"] * D[1]
    box_m = hot & (V[:, 0] > x0) & (V[:, 0] < x1) & (V[:, 1] > y0) & (V[:, 1] < y1)
    E = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    for side, sgn in (("left", -1.0), ("right", 1.0)):
        inb = box_m & (sgn * V[:, 2] > eb["inner"] * D[2]) & (sgn * V[:, 2] < eb["half_width"] * D[2])
        ids = np.flatnonzero(inb)
        m = None
        if len(ids):
            e = E[inb[E[:, 0]] & inb[E[:, 1]]]
            G = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(len(V), len(V)))
            _, lab = connected_components(G, directed=False)
            best = -1.0
            for lb in np.unique(lab[ids]):  # the loop: the component widest along Z
                mm = ids[lab[ids] == lb]
                if np.ptp(V[mm, 2]) > best:
                    best, m = float(np.ptp(V[mm, 2])), mm
        for kind in ("inner", "outer"):
            name = f"eye_{kind}_{side}"
            if m is not None and len(m) >= 2:
                yc = 0.5 * (V[m, 1].min() + V[m, 1].max())
                dy = np.abs(V[m, 1] - yc)
                band = m[dy <= max(eb["band"] * 0.5 * np.ptp(V[m, 1]), dy.min()) + 1e-9]
                zz = sgn * V[band, 2]
                if kind == "inner":
                    j = band[np.argmin(zz + eb["rear_weight"] * (V[band, 0] - V[band, 0].min()))]
                else:
                    j = band[np.argmax(zz)]
                out[name] = _lm(V[j], j, 0.7, f"{side} eye-opening loop (top 10 % curvature, "
                                f"half box at the bridge): {kind} end at the loop's mid height")
            else:
                guess = [-0.015, -0.005, 0.020] if kind == "inner" else [-0.017, -0.005, 0.045]
                g = bridge + np.array([guess[0], guess[1], sgn * guess[2]])
                out[name] = _lm(g, -1, 0.1, "fallback: no high-curvature vertex in the eye "
                                "box; typical offset from the bridge")


def _alar(V, F, out, tip, prof, chin=None):
    occ = {}
    if ALAR_RULE in ("occlusion", "combo") and chin is not None:
        r = _alar_from_occlusion(V, F, out, tip, chin)
        occ = r
        if ALAR_RULE == "occlusion" and all(v is not None for v in r.values()):
            for side, p in r.items():
                out[f"alar_{side}"] = _lm(p, -1, 0.6, "nose occlusion curve (camera below "
                                          "the chin): local minimum of p.(0.2,0,+-1) "
                                          "closest to the proportional guess")
            return
    ya = tip[1] - 0.002
    P, _, seg = _section_segments(V, F, 1, ya)
    ein = {s: out[f"eye_inner_{s}"].position for s in ("left", "right")}
    eout = {s: out[f"eye_outer_{s}"].position for s in ("left", "right")}
    for side, sgn in (("left", -1.0), ("right", 1.0)):
        name = f"alar_{side}"
        zi, zo = abs(ein[side][2]), abs(eout[side][2])
        guess = np.array([ein[side][0], tip[1], sgn * (zi + 0.2 * (zo - zi))])
        if occ.get(side) is not None:
            guess = occ[side].copy()
            guess[1] = ya
        zmid = 0.5 * (zi + zo)
        found = None
        if len(seg):
            # front-visible contour of the section: max X per Z bin
            a, b = P[seg[:, 0]], P[seg[:, 1]]
            zs = np.arange(0.0, zmid, 0.0005)
            best = np.full(len(zs), -np.inf)
            za, zb = sgn * a[:, 2], sgn * b[:, 2]
            for k, z in enumerate(zs):
                m = ((za - z) * (zb - z) <= 0) & (za != zb)
                if m.any():
                    t = (z - za[m]) / (zb[m] - za[m])
                    xs = a[m, 0] + t * (b[m, 0] - a[m, 0])
                    best[k] = xs.max()
            ok = np.isfinite(best)
            if ok.sum() > 10:
                zs, xs = zs[ok], gaussian_filter1d(best[ok], 1.0)
                f = 0.2 * xs + zs
                cand = [k for k in range(1, len(f) - 1) if f[k] <= f[k - 1] and f[k] < f[k + 1]]
                cand = [k for k in cand if zs[k] > 0.003]
                if cand:
                    pts = np.array([[xs[k], ya, sgn * zs[k]] for k in cand])
                    found = pts[np.argmin(np.linalg.norm(pts - guess, axis=1))]
        if found is not None:
            out[name] = _lm(found, -1, 0.6, "front contour at the tip height: local minimum of "
                            "p.(0.2,0,+-1) closest to the proportional guess")
        else:
            out[name] = _lm(guess, -1, 0.1, "fallback: proportional guess (tip height, "
                            "inner-eye depth, 0.2 from inner to outer eye)")


# --------------------------------------------------------------------------- nose occlusion
#: nose occlusion curve: camera on the symmetry plane, this offset from the chin (m)
NOSE_CAMERA_OFFSET = (0.10, -0.20)


#: alar rule: "multipie" (default) = Multi-PIE 31/35, the alar base at the subnasale's
#: height (:func:`_alar_multipie`). The former rules find a different point, the alar
#: crease at the nose-tip height: "combo" = the occlusion-curve candidate seeds the
#: section-contour valley search; "occlusion" = the occlusion-curve candidate itself;
#: "section" = the section contour with the proportional guess
ALAR_RULE = "multipie"


#: *Multi-PIE alar points: at the subnasale's height plus this (m) ...
ALAR_ABOVE_SUBNASALE = 0.0005


#: *... this fraction of the outer eye corners' mean |z| out from the midline
ALAR_Z_EYE_OUTER = 0.28


def _alar_multipie(V, F, out, subn):
    """*Multi-PIE 31/35 (the outer ends of the lower nose contour, where the alar base
    meets the upper lip): at the subnasale's height, ``ALAR_Z_EYE_OUTER`` x the outer eye
    corners' mean |z| from the midline, on the first surface seen from the front."""
    zo = 0.5 * (abs(out["eye_outer_left"].position[2]) + abs(out["eye_outer_right"].position[2]))
    y = subn[1] + ALAR_ABOVE_SUBNASALE
    for side, sgn in (("left", -1.0), ("right", 1.0)):
        p = np.array([subn[0], y, sgn * ALAR_Z_EYE_OUTER * zo])
        hit = _front_hit(V, F, p)
        conf = min(out["eye_outer_left"].confidence, out["eye_outer_right"].confidence,
                   out["subnasale"].confidence)
        if hit is not None and abs(hit[0] - subn[0]) < 0.03:
            out[f"alar_{side}"] = _lm(hit, -1, 0.8 * conf, "subnasale height, "
                                      f"{ALAR_Z_EYE_OUTER:g} x the outer eye corners' |z|, "
                                      "on the surface seen from the front (Multi-PIE 31/35)")
        else:
            out[f"alar_{side}"] = _lm(p + [-0.008, 0, 0], -1, 0.1, "fallback: no surface in "
                                      "front at the subnasale height; typical offset")


ALAR_BAND_UP = 0.005  #: occlusion-curve candidates at most this far above the tip (m)


NOSE_PLANE_BELOW_TIP = 0.005  #: only geometry above the nose tip height minus this (m)


def _ray_hits(O, D, A, B, C, eps=1e-9, *, cells=64):
    """Whether the segments O -> O + D (k, 3) from one origin O (3,) hit any triangle
    (A, B, C) (t, 3) strictly inside: (k,) bool.

    All segments share their origin, so triangles and segment ends are projected
    (gnomonic, about the mean direction) onto a plane in front of ``O`` and binned in a
    ``cells`` x ``cells`` grid; each segment is tested (Moeller-Trumbore) only against the
    triangles whose projected box covers its cell: the same answer as testing every pair
    (:func:`_ray_hits_all`), in about O(k + t) instead of O(k t). Triangles reaching
    behind the projection plane are tested against every segment."""
    O = np.asarray(O, np.float64)
    D = np.asarray(D, np.float64)
    out = np.zeros(len(D), bool)
    if len(D) == 0 or len(A) == 0:
        return out
    w = D.sum(0)
    if not np.linalg.norm(w) > 0:
        return _ray_hits_all(O, D, A, B, C, eps)
    w /= np.linalg.norm(w)
    e1 = np.cross(w, [1.0, 0, 0] if abs(w[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(w, e1)
    dq = D @ w
    if not (dq > 1e-12).all():
        return _ray_hits_all(O, D, A, B, C, eps)
    uq = np.stack([D @ e1, D @ e2], 1) / dq[:, None]
    T3 = np.stack([A, B, C], 1) - O                       # (t, 3, 3)
    dt = T3 @ w
    front = (dt > 1e-12 * max(1.0, float(np.abs(T3).max()))).all(1)
    ut = np.stack([T3 @ e1, T3 @ e2], 2) / np.where(front[:, None], dt, 1.0)[:, :, None]
    lo_q, hi_q = uq.min(0), uq.max(0)
    span = np.maximum(hi_q - lo_q, 1e-12)
    g = lambda x, k: np.clip(np.floor((x - lo_q[k]) / span[k] * cells).astype(np.int64), 0, cells - 1)  # noqa: E731
    tri = np.flatnonzero(front)
    bl, bh = ut[tri].min(1), ut[tri].max(1)
    inside = (bh[:, 0] >= lo_q[0]) & (bl[:, 0] <= hi_q[0]) & (bh[:, 1] >= lo_q[1]) & (bl[:, 1] <= hi_q[1])
    tri, bl, bh = tri[inside], bl[inside], bh[inside]
    x0, x1, y0, y1 = g(bl[:, 0], 0), g(bh[:, 0], 0), g(bl[:, 1], 1), g(bh[:, 1], 1)
    nx, ny = x1 - x0 + 1, y1 - y0 + 1
    cnt = nx * ny
    rep = np.repeat(np.arange(len(tri)), cnt)
    off = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    cx = x0[rep] + off % nx[rep]
    cy = y0[rep] + off // nx[rep]
    cell_t = cx * cells + cy
    order = np.argsort(cell_t, kind="stable")
    cell_t, tri_c = cell_t[order], tri[rep[order]]
    start = np.searchsorted(cell_t, np.arange(cells * cells))
    stop = np.searchsorted(cell_t, np.arange(cells * cells), side="right")
    cq = g(uq[:, 0], 0) * cells + g(uq[:, 1], 1)
    back = np.flatnonzero(~front)                        # always tested
    for c in np.unique(cq):
        qi = np.flatnonzero(cq == c)
        ti = np.concatenate([tri_c[start[c]:stop[c]], back])
        if len(ti):
            out[qi] = _ray_hits_all(O, D[qi], A[ti], B[ti], C[ti], eps)
    return out


def _ray_hits_all(O, D, A, B, C, eps=1e-9):
    """:func:`_ray_hits` by testing every segment against every triangle (in chunks)."""
    out = np.zeros(len(D), bool)
    e1, e2 = B - A, C - A
    for s in range(0, len(D), 256):
        d = D[s:s + 256][:, None, :]
        p = np.cross(d, e2[None])
        det = np.einsum("kti,ti->kt", p, e1)
        ok = np.abs(det) > 1e-20
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        tv = (O[None, :] - A)[None]  # (1, t, 3): one origin for all rays
        u = (tv * p).sum(-1) * inv
        q = np.cross(tv, e1[None])
        v = (d * q).sum(-1) * inv
        t = (q * e2[None]).sum(-1) * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-6) & (t < 1 - 1e-4)
        out[s:s + 256] = hit.any(1)
    return out


def nose_occlusion_curve(V, F, tip, chin, *, half_width=None, camera=None,
                         plane_below_tip=NOSE_PLANE_BELOW_TIP):
    """The nose occlusion curve of §6/§7 (canonical frame).

    A camera on the symmetry plane offset from the chin looks up at the face; only the
    surface above a horizontal plane slightly below the nose tip counts (the mouth would
    hide the nose). The curve is the boundary of the completely visible triangles: it
    wraps across the front of the nose and runs along the creases where the nose wings
    hide the cheek.

    Parameters
    ----------
    V : (n, 3) float64
        Canonical frame (+X forward, +Y up, +Z right).
    F : (m, 3) int64
    tip, chin : (3,) float64
        Nose tip and chin landmarks.
    half_width : float, optional
        Keep |z| below this (default 4 cm).
    camera : (3,) float64, optional
        Camera position (default ``chin + (0.10, -0.20, 0)``).
    plane_below_tip : float

    Returns
    -------
    list of (k, 3) float64
        Polylines (edges between visible and not visible triangles, chained), longest
        first; each runs through mesh vertices.
    """
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    tip = np.asarray(tip, dtype=np.float64)
    chin = np.asarray(chin, dtype=np.float64)
    hw = 0.04 if half_width is None else float(half_width)
    cam = (np.array([chin[0] + NOSE_CAMERA_OFFSET[0], chin[1] + NOSE_CAMERA_OFFSET[1], 0.0])
           if camera is None else np.asarray(camera, dtype=np.float64))
    y0 = tip[1] - plane_below_tip
    Cf = V[F].mean(1)
    above = (V[F, 1] > y0).all(1)
    near = above & (np.abs(Cf[:, 2]) < hw) & (Cf[:, 1] < tip[1] + 0.03) \
        & (Cf[:, 0] > tip[0] - 0.05)
    occ = above & (Cf[:, 0] > tip[0] - 0.07) & (np.abs(Cf[:, 2]) < hw + 0.02) \
        & (Cf[:, 1] < tip[1] + 0.05)
    fi = np.flatnonzero(near)
    if len(fi) == 0:
        return []
    vid = np.unique(F[fi])
    A, B, C = V[F[occ, 0]], V[F[occ, 1]], V[F[occ, 2]]
    hidden = np.zeros(len(V), bool)
    hidden[vid] = _ray_hits(cam, V[vid] - cam, A, B, C)
    n = np.cross(V[F[fi, 1]] - V[F[fi, 0]], V[F[fi, 2]] - V[F[fi, 0]])
    facing = np.einsum("ij,ij->i", n, cam - Cf[fi]) > 0
    vis = np.zeros(len(F), bool)
    vis[fi] = facing & ~hidden[F[fi]].any(1)
    # boundary edges: between a visible triangle and a non-visible one of the region
    E = np.concatenate([F[fi][:, [0, 1]], F[fi][:, [1, 2]], F[fi][:, [2, 0]]])
    fe = np.tile(fi, 3)
    Es = np.sort(E, axis=1)
    key = Es[:, 0] * len(V) + Es[:, 1]
    order = np.argsort(key, kind="stable")
    key, fe, Es = key[order], fe[order], Es[order]
    same = np.flatnonzero(key[:-1] == key[1:])
    bnd = Es[same][vis[fe[same]] != vis[fe[same + 1]]]
    if len(bnd) == 0:
        return []
    u, inv = np.unique(bnd, return_inverse=True)
    chains = _chain(len(u), inv.reshape(-1, 2))
    lines = [V[u[idx]] for idx, _ in chains if len(idx) >= 2]
    lines.sort(key=lambda L: -np.linalg.norm(np.diff(L, axis=0), axis=1).sum())
    return lines


def _alar_from_occlusion(V, F, out, tip, chin):
    """*Alar points from the nose occlusion curve (paper §6): local minima of
    p . (0.2, 0, +-1) along the curve between the eyes' midpoints, the one closest to the
    proportional guess. Returns {side: (3,) or None}."""
    ein = {s: out[f"eye_inner_{s}"].position for s in ("left", "right")}
    eout = {s: out[f"eye_outer_{s}"].position for s in ("left", "right")}
    zmid = max(0.5 * (abs(ein[s][2]) + abs(eout[s][2])) for s in ein)
    lines = nose_occlusion_curve(V, F, tip, chin, half_width=zmid)
    res = {}
    for side, sgn in (("left", -1.0), ("right", 1.0)):
        zi, zo = abs(ein[side][2]), abs(eout[side][2])
        guess = np.array([ein[side][0], tip[1], sgn * (zi + 0.2 * (zo - zi))])
        zm = 0.5 * (zi + zo)
        cand = []
        for L in lines:
            f = 0.2 * L[:, 0] + sgn * L[:, 2]
            for k in range(len(L)):
                if not (0.003 < sgn * L[k, 2] < zm and L[k, 1] < tip[1] + ALAR_BAND_UP):
                    continue
                lo, hi = max(k - 3, 0), min(k + 4, len(L))
                if f[k] <= f[lo:hi].min() + 1e-12:
                    cand.append(L[k])
        res[side] = (min(cand, key=lambda p: np.linalg.norm(p - guess)) if cand else None)
    return res
