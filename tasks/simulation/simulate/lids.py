"""The lid margins and where the lid muscles move them (pure: arrays in, arrays out).

Why the margins are driven directly
-----------------------------------
The lids close by the pretarsal and preseptal orbicularis oculi drawing each tarsal plate
(the stiff strip along a lid margin) over the eyeball towards the other lid; they open
by the levator lifting the upper tarsal plate. Those strips are a few millimetres high,
thinner than the flesh tets of a model (a tet often spans a whole lid), so fibres
embedded in the tets cannot draw the margins together: a circumferential ring
shrinking towards its centre scales the opening down, it never closes it. The margins
are therefore given targets, like the tarsal plates they stand for: every margin point
of a lid is pulled (:class:`tasks.simulation.simulate.core.PointTargets`) towards its
target, ``activation`` times the way from rest, while the eyeballs
(:class:`~tasks.simulation.simulate.core.Obstacles`) keep it on the globe and the
flesh follows elastically.

The margins (:func:`lid_margins`)
---------------------------------
Seen from the front, the fissure is where rays reach the eyeball before any skin
(:func:`tasks.simulation.metrics.eyeball_rays`). In each column of the ray grid (a
fixed position across the face) the fissure runs from ``v_lo`` to ``v_hi`` (height
along ``up``); the upper margin point is the skin vertex nearest to where a ray just
above ``v_hi`` first meets the skin, the lower one likewise just below ``v_lo``. To
close, both move along ``up`` towards the meeting height ``v_lo + meet (v_hi - v_lo)``
(``meet`` < 0.5: the upper lid travels most of the way, as in a blink), and stop
``gap_m / 2`` short of it (never moving away from it): margins driven onto one line
would squash the triangles at the corners of the fissure (the canthi, where the upper
and lower lids are mesh neighbours) to nothing and fold them over. A gap much narrower than the fissure hides the eyeball
all the same (a ray through it is a tiny share of the eyeball's front half). To open,
the upper one moves up by ``open_lift`` times the local fissure height.
"""

from __future__ import annotations

import numpy as np

from anatomorph.tasks.geometry import first_ray_hits
from anatomorph.tasks.simulation.metrics import eyeball_rays

__all__ = ["lid_margins", "MEET", "OPEN_LIFT", "CLOSED_GAP_M"]

#: where the lids meet, as a fraction of the fissure height from the lower margin
MEET = 0.3
#: how far the levator lifts the upper margin, as a fraction of the fissure height
OPEN_LIFT = 0.3
#: the gap (m, canonical) the closed margins leave between them
CLOSED_GAP_M = 2e-4


def lid_margins(skin_V, skin_F, eye_V, eye_F, *, front, up, n_across: int = 96,
                probe_m: float = 4e-4, meet: float = MEET, open_lift: float = OPEN_LIFT,
                gap_m: float = CLOSED_GAP_M) -> dict:
    """The margin vertices of the lids over one eyeball and their closing and opening
    displacements (module docstring).

    Parameters
    ----------
    skin_V : (n, 3); skin_F : (m, 3) — the skin at rest (lids and the eye pocket included)
    eye_V, eye_F — the eyeball
    front, up : (3,) the face's forward and upward directions
    n_across : rays per side of the grid over the eyeball's outline
    probe_m : how far beyond the fissure's edge the probe rays meet the lids
    gap_m : the gap the closed margins leave between them

    Returns
    -------
    dict: ``vid`` (k,) skin vertex ids, ``upper`` (k,) bool (upper lid), ``close`` (k, 3)
    and ``open`` (k, 3) displacements at full activation (``open`` is zero on the lower
    lid), ``height`` (k,) the fissure height of each point's column; all empty when no
    ray reaches the eyeball (a closed fissure)
    """
    skin_V = np.asarray(skin_V, np.float64)
    skin_F = np.asarray(skin_F, np.int64)
    r = eyeball_rays(eye_V, eye_F, skin_V, skin_F, front, n_across=n_across, up=up)
    f, su, sv = r["basis"]
    empty = {"vid": np.zeros(0, np.int64), "upper": np.zeros(0, bool), "close": np.zeros((0, 3)),
             "open": np.zeros((0, 3)), "height": np.zeros(0)}
    vis = r["visible"]
    if not vis.any():
        return empty
    cols = np.unique(r["u"][vis])
    lo = np.array([r["v"][vis & (r["u"] == c)].min() for c in cols])
    hi = np.array([r["v"][vis & (r["u"] == c)].max() for c in cols])
    cell = float(np.diff(np.unique(r["v"]))[:1].sum()) or 0.0
    start = r["origins"][0] @ f
    rows = []
    for upper, vv in ((True, hi + 0.5 * cell + probe_m), (False, lo - 0.5 * cell - probe_m)):
        O = start * f[None] + cols[:, None] * su[None] + vv[:, None] * sv[None]
        hit = first_ray_hits(O, np.broadcast_to(r["dir"], O.shape), skin_V, skin_F)
        for j in np.flatnonzero(hit >= 0):
            tri = skin_F[hit[j]]
            P = skin_V[tri]
            d = (P @ su - cols[j]) ** 2 + (P @ sv - vv[j]) ** 2  # across the view
            rows.append((int(tri[int(np.argmin(d))]), upper, lo[j], hi[j]))
    if not rows:
        return empty
    vid = np.array([x[0] for x in rows], np.int64)
    # one entry per vertex: the first column that chose it (upper lid first)
    _, first = np.unique(vid, return_index=True)
    first = np.sort(first)
    vid = vid[first]
    upper = np.array([rows[i][1] for i in first], bool)
    lo_, hi_ = (np.array([rows[i][k] for i in first], np.float64) for k in (2, 3))
    h = hi_ - lo_ + cell
    v0 = skin_V[vid] @ sv
    v_meet = lo_ - 0.5 * cell + meet * h
    # stop half the gap short of the meeting height, never moving away from it
    dv = np.where(upper, np.minimum(v_meet + 0.5 * gap_m - v0, 0.0), np.maximum(v_meet - 0.5 * gap_m - v0, 0.0))
    close = dv[:, None] * sv[None]
    opn = np.where(upper, open_lift * h, 0.0)[:, None] * sv[None]
    return {"vid": vid, "upper": upper, "close": close, "open": opn, "height": h}
