"""Turn ``templates/tissue_depths.json`` + a skin + HM08 helpers into the plain arrays
:func:`tasks.template.bones.core.fit_bones` takes. File reading is confined to
:func:`load_table` and :func:`load_stl`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from anatomorph.templates import template_file
from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.heads import hm08
from anatomorph.tasks.template.bones.core import prepare_bone, vertex_normals

TABLE_PATH = template_file("tissue_depths.json")
PART = {"cranium": 0, "jaw": 1}


def load_table(path=TABLE_PATH) -> dict:
    return json.loads(Path(path).read_text(encoding="utf-8"))


def load_stl(path):
    """``(V, F, vmap)`` of an STL read with ``process=False`` and welded by
    :func:`prepare_bone` (``vmap``: welded vertex of every file vertex, -1 dropped)."""
    import trimesh

    m = trimesh.load(str(path), process=False, force="mesh")
    return prepare_bone(np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64))


def _skin_vertex(hm08_vid_field, vid):
    j = np.flatnonzero(hm08_vid_field == int(vid))
    if len(j) == 0:
        raise MeshError(f"skin has no vertex for HM08 vertex {vid}")
    return int(j[0])


def hm08_offset(skin_V, skin_hm08, base_V):
    """(3,) translation from ``hm_to_canonical(base)`` to the skin's canonical frame
    (mean over skin vertices that carry an HM08 id; Z forced to 0)."""
    ok = skin_hm08 >= 0
    if ok.sum() < 10:
        raise MeshError("skin carries too few HM08 vertex ids to place the HM08 helpers")
    off = (skin_V[ok] - hm08.hm_to_canonical(base_V[skin_hm08[ok]])).mean(0)
    off[2] = 0.0
    return off


def helper_points(base, group, off):
    """Canonical positions of the vertices of an HM08 helper group."""
    Fg, _ = base.triangulate(base.group_faces(group))
    u = np.unique(Fg)
    return hm08.hm_to_canonical(base.V[u]) + off, Fg, u


def resolve(table, skin_V, skin_F, skin_hm08, landmarks, base, skull_V, jaw_V, parts=None):
    """Arrays for :func:`fit_bones` from the table.

    Parameters
    ----------
    table : dict (tissue_depths.json)
    skin_V : (n, 3) float64, skin_F : (m, 3) int64, skin_hm08 : (n,) int64
    landmarks : dict name -> (3,) canonical template landmarks
    base : hm08.BaseMesh
    skull_V, jaw_V : bone vertices (source frame), for id range checks
    parts : dict, optional
        The refined skin's parts (``tasks.template_skin`` ``TemplateSkin.parts``: ``eye_l``,
        ``eye_r``, ``teeth_upper``, ``teeth_lower`` with ``V``, ``F``); when given, eyes and
        teeth come from them instead of the raw HM08 helpers.

    Returns
    -------
    dict with names, skin_pts, skin_nrm, depth_m, bone_part, bone_vid, dental_*,
    warp_target, to_teeth (per landmark: its bone vertex is a warp pair; its depth is
    measured to the teeth too: table fields ``warp`` and ``measured_to``), skin_nrm (the
    outward skin normal, or for a midline row with ``aim_deg`` the direction the bone is
    aimed along), teeth_meshes
    (upper and lower teeth ``(V, F)``), eye_centres, eye_radius, teeth (dict group ->
    (V, F) canonical, the dental groups)
    """
    N = vertex_normals(skin_V, skin_F)
    names, pts, nrm, dep, part, bvid = [], [], [], [], [], []
    warp, to_teeth = [], []

    def add(name, sidx, pos, row, bid):
        warp.append(bool(row.get("warp", True)))
        to_teeth.append(row.get("measured_to", "bone") == "teeth_or_bone")
        names.append(name)
        pts.append(pos)
        nrm.append(N[sidx])
        dep.append(row["depth_mm"] * 1e-3)
        part.append(PART[row["bone_part"]])
        bvid.append(int(bid))

    for row in table["landmarks"]:
        sk = row["skin"]
        if row["side"] == "midline":
            if "template_landmark" in sk and sk["template_landmark"] in landmarks:
                p = np.asarray(landmarks[sk["template_landmark"]], np.float64)
                i = int(np.argmin(np.linalg.norm(skin_V - p, axis=1)))
            else:
                i = _skin_vertex(skin_hm08, sk["hm08_vid"])
                p = skin_V[i]
            p = p.copy()
            p[2] = 0.0
            n = N[i].copy()
            n[2] = 0.0
            if "aim_deg" in row:
                # the bone is aimed into the head at this angle above the horizontal
                # (canonical -X, in the mid-sagittal plane) instead of along the normal
                a = np.radians(float(row["aim_deg"]))
                n = np.array([np.cos(a), -np.sin(a), 0.0])
            add(row["name"], i, p, row, row["bone"]["vid"])
            nrm[-1] = n / np.linalg.norm(n)
        else:
            ir = _skin_vertex(skin_hm08, sk["hm08_vid_right"])
            pr = skin_V[ir].copy()
            nr = N[ir].copy()
            add(row["name"] + "_right", ir, pr, row, row["bone"]["vid_right"])
            add(row["name"] + "_left", ir, pr * [1, 1, -1], row, row["bone"]["vid_left"])
            nrm[-1] = nr * [1, 1, -1]
    off = hm08_offset(skin_V, skin_hm08, base.V)
    eyes = []
    rad = 0.0
    PARTKEY = {"helper-r-eye": "eye_r", "helper-l-eye": "eye_l",
               "helper-upper-teeth": "teeth_upper", "helper-lower-teeth": "teeth_lower"}

    def group(g):
        if parts is not None:
            p = parts[PARTKEY[g]]
            return np.asarray(p["V"], np.float64), np.asarray(p["F"], np.int64)
        P, Fg, u = helper_points(base, g, off)
        loc = np.full(base.V.shape[0], -1, dtype=np.int64)
        loc[u] = np.arange(len(u))
        return P, loc[Fg]

    for g in ("helper-r-eye", "helper-l-eye"):
        P, _ = group(g)
        c = P.mean(0)
        eyes.append(c)
        rad = max(rad, float(np.linalg.norm(P - c, axis=1).max()))
    teeth = {}
    dsrc_part, dsrc_vid, ddst = [], [], []
    for key, d in sorted(table.get("dental", {}).items()):
        if not isinstance(d, dict) or "vid" not in d:
            continue
        P, Fl = group(d["hm08_group"])
        teeth[d["hm08_group"]] = (P, Fl)
        mid = np.abs(P[:, 2]) <= 0.003
        if not mid.any():
            raise MeshError(f"{d['hm08_group']}: no vertex within 3 mm of the mid-plane")
        sel = mid & (P[:, 0] >= P[mid, 0].max() - 0.003)
        Q = P[sel]
        q = Q[np.argmin(Q[:, 1])] if d["edge"] == "lowest" else Q[np.argmax(Q[:, 1])]
        q = q.copy()
        q[2] = 0.0
        dsrc_part.append(PART[d["bone_part"]])
        dsrc_vid.append(int(d["vid"]))
        ddst.append(q)
    hard = [group(g) for g in ("helper-upper-teeth", "helper-lower-teeth")]
    return dict(names=names, warp_target=np.array(warp, bool), to_teeth=np.array(to_teeth, bool),
                teeth_meshes=hard, skin_pts=np.array(pts), skin_nrm=np.array(nrm),
                depth_m=np.array(dep), bone_part=np.array(part, np.int64),
                bone_vid=np.array(bvid, np.int64), dental_src_part=np.array(dsrc_part, np.int64),
                dental_src_vid=np.array(dsrc_vid, np.int64), dental_dst=np.array(ddst).reshape(-1, 3),
                eye_centres=np.array(eyes), eye_radius=rad, teeth=teeth)


def fit_kwargs(r: dict) -> dict:
    """The per-landmark keyword arguments of :func:`fit_bones` from :func:`resolve`'s dict."""
    keys = ("skin_pts", "skin_nrm", "depth_m", "bone_part", "bone_vid", "dental_src_part",
            "dental_src_vid", "dental_dst", "eye_centres", "eye_radius", "warp_target", "to_teeth")
    return {**{k: r[k] for k in keys}, "teeth": r["teeth_meshes"]}
