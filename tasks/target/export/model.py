"""Cached ``export_model`` step: the ``OUT/<name>/model/`` folder.

Everything the per-target flow computed in the canonical frame (metres, template size) is
mapped into the **target's own frame and units** by the orientation step's similarity
``T_canonical_to_target`` (4x4, ``x' = s R x + t``) and written in formats that open in
ParaView / Blender / MeshLab (VTU via meshio, binary PLY, JSON, PNG).

Pure part (top of this module): :func:`similarity`, :func:`apply`, :func:`transform_tets`,
:func:`transform_mesh`, :func:`node_skin_map` (the fibres: :func:`anatomorph.tasks.tetmesh.deformed_fibres`). A similarity with
a negative determinant (a mirror) would turn every tet and triangle inside out: tets get
two nodes swapped and triangles reversed, so signed volumes stay positive and normals
outward (the orientation step never returns one, but it is checked and reported).

Files (keys of the returned dict, relative to ``OUT/<name>/``)
--------------------------------------------------------------
``model/flesh.vtu``
    tets; point data ``surface_label`` (0 interior, 1 skin, 2 cranium, 3 jaw, 4 ears/horns),
    ``skin_face`` (index of the ``model/skin.ply`` triangle a skin node is bound to,
    -1 for other nodes) and ``skin_bary`` (3 barycentric coordinates in it);
    cell data ``muscle_id`` (index into ``model.json`` ``muscles``, -1 none; the
    heaviest muscle of the tet), ``muscle_weight`` (volume fraction), ``fibre`` (unit
    fibre direction in the target frame), ``muscle_id_2`` / ``muscle_weight_2`` /
    ``fibre_2`` (the second muscle, when the embedding keeps two), ``volume``
    (target units^3), ``min_dihedral_deg``.
``model/skin.ply`` (when the morphed skin is given), ``model/cranium.ply``,
``model/jaw.ply``, ``model/eye_left.ply``, ``model/eye_right.ply``,
``model/teeth_upper.ply``, ``model/teeth_lower.ply``, ``model/tongue.ply``
``model/joint.json``: condyles, unit axis, range and the condyles' slide (its length in
the target's units; angles do not scale).
``model/muscles.json``: the B-spline lattices (template_muscles format; control points in
the target frame: a B-spline solid maps exactly under an affine map of its control points).
``model/muscles/<name>.ply``: each muscle's surface mesh.
``model/model.json``: units, frames, transforms, counts, muscle names, template and input
digests, the step version and code hash.
``model/preview.png`` (drawn by the ``model_preview`` step, tasks/previews/model.py): the
anatomy inside a cut-away skin (canonical orientation).
``model/report.json``: quality of the exported tets and the checks made here (with the
skin: ``skin_self_intersecting_triangles``, and a warning when it is not 0).
"""

from __future__ import annotations

import json

import numpy as np

from anatomorph.tasks.steps import _code_hash, step
from anatomorph.tasks.store import Ref, canonical_json, encode_ply
from anatomorph.tasks.errors import InputError, MeshError
from anatomorph.tasks.geometry import apply_transform, self_intersecting_faces
from anatomorph.tasks import tetmesh

#: template parts NPZ prefix -> exported file stem
PART_FILES = {"eye_l": "eye_left", "eye_r": "eye_right", "teeth_upper": "teeth_upper",
              "teeth_lower": "teeth_lower", "tongue": "tongue"}
LABEL_NAMES = {0: "interior", 1: "skin", 2: "cranium", 3: "jaw", 4: "ears_horns"}


# ------------------------------------------------------------------ pure part
def similarity(T) -> dict:
    """Decompose a 4x4 similarity ``T``: ``A (3, 3) = s R``, ``t (3,)``, ``scale``,
    ``det`` (of A), ``error`` (max |A^T A / s^2 - I|: 0 for a similarity)."""
    T = np.asarray(T, np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise MeshError(f"transform must be a finite 4x4 matrix, got shape {T.shape}")
    A, t = T[:3, :3], T[:3, 3]
    det = float(np.linalg.det(A))
    if abs(det) < 1e-300:
        raise MeshError("transform is singular")
    s = abs(det) ** (1.0 / 3.0)
    err = float(np.abs(A.T @ A / s ** 2 - np.eye(3)).max())
    return {"A": A, "t": t, "scale": s, "det": det, "error": err}


def apply(T, P) -> np.ndarray:
    """``P (n, 3)`` mapped by the 4x4 affine ``T``."""
    return apply_transform(T, np.asarray(P, np.float64).reshape(-1, 3))


def transform_tets(T, TV, TT):
    """Tets mapped by ``T``; with a negative determinant two nodes of every tet are
    swapped so the signed volumes stay positive. Returns ``(TV', TT', flipped)``."""
    TT = np.asarray(TT, np.int64)
    flipped = np.linalg.det(np.asarray(T, np.float64)[:3, :3]) < 0
    if flipped:
        TT = TT[:, [0, 2, 1, 3]]
    return apply(T, TV), TT, bool(flipped)


def transform_mesh(T, V, F):
    """Triangle mesh mapped by ``T`` (faces reversed for a negative determinant)."""
    F = np.asarray(F, np.int64)
    if np.linalg.det(np.asarray(T, np.float64)[:3, :3]) < 0:
        F = F[:, ::-1]
    return apply(T, V), F


def rotate_directions(T, D) -> np.ndarray:
    """Unit directions ``D (..., 3)`` under the linear part of ``T`` (normalised)."""
    D = np.asarray(D, np.float64)
    out = D @ np.asarray(T, np.float64)[:3, :3].T
    n = np.linalg.norm(out, axis=-1, keepdims=True)
    return np.where(n > 1e-300, out / np.maximum(n, 1e-300), 0.0)


def node_skin_map(n_nodes: int, skin_nodes, skin_face, skin_bary):
    """Per-node ``skin_face (n,)`` (-1 unbound) and ``skin_bary (n, 3)``."""
    face = -np.ones(n_nodes, np.int64)
    bary = np.zeros((n_nodes, 3))
    sn = np.asarray(skin_nodes, np.int64)
    face[sn] = np.asarray(skin_face, np.int64)
    bary[sn] = np.asarray(skin_bary, np.float64)
    return face, bary


def node_labels(n_nodes: int, bface, bface_label) -> np.ndarray:
    """Largest boundary label of the faces around each node (0 interior)."""
    lab = np.zeros(n_nodes, np.int64)
    bface = np.asarray(bface, np.int64)
    bl = np.asarray(bface_label, np.int64)
    for k in sorted(set(bl.tolist())):
        nodes = bface[bl == k].ravel()
        lab[nodes] = np.maximum(lab[nodes], k)
    return lab


# ------------------------------------------------------------------ step
def _fmt(x):
    return json.loads(canonical_json(x))


def _target_similarity(st, orientation: Ref):
    """The orientation's ``T_canonical_to_target`` and its decomposition; warnings when it
    is a mirror (tets and triangles are re-oriented then) or not a similarity."""
    ori = st.load_json(orientation)
    if "T_canonical_to_target" not in ori:
        raise InputError(f"orientation {orientation}", "has no T_canonical_to_target")
    T = np.asarray(ori["T_canonical_to_target"], np.float64)
    try:
        sim = similarity(T)
    except MeshError as e:
        raise InputError(f"orientation {orientation}", str(e)) from e
    warnings = []
    if sim["det"] < 0:
        warnings.append("T_canonical_to_target has a negative determinant (a mirror): tets "
                        "and triangles were re-oriented")
    if sim["error"] > 1e-6:
        warnings.append(f"T_canonical_to_target is not a similarity (error {sim['error']:.2e})")
    return T, sim, warnings


def _tet_muscles(st, A, embed, nT, TVc, TTc):
    """Per-tet muscle ids, weights and fibres (canonical): from the remeshed tets' own
    arrays, else from the template's embedding (template connectivity only; fibres
    deformed by the morph when the template positions are given); None without either."""
    if "muscle_id" in A:
        return A["muscle_id"], A["weight"], A["fibre"]
    if embed is None:
        return None, None, None
    E = st.load_arrays(embed)
    if len(E["muscle_id"]) != nT:
        raise InputError(f"muscle embedding {embed}", f"has {len(E['muscle_id'])} tets, "
                         f"the flesh {nT} (the embedding needs the template connectivity)")
    mid, wt = E["muscle_id"], E["weight"]
    fib = E["fibre"]
    if "TV_template" in A:
        fib = tetmesh.deformed_fibres(np.asarray(A["TV_template"], np.float64), TVc, TTc, fib)
    return mid, wt, fib


def _flesh(st, T, tets_npz: Ref, embed):
    """``model/flesh.vtu``: the tets in the target frame with their point data (surface
    labels, skin binding) and cell data (volume, quality, muscles). Returns
    ``(ref, TV, TT, mid, sface, flipped)``."""

    A = st.load_arrays(tets_npz)
    TVc, TTc = np.asarray(A["TV"], np.float64), np.asarray(A["TT"], np.int64)
    nT, nV = len(TTc), len(TVc)
    if "bface" in A and "bface_label" in A:
        lab = node_labels(nV, A["bface"], A["bface_label"])
    else:
        BF, _, _ = tetmesh.boundary_faces(TTc)
        lab = np.zeros(nV, np.int64)
        lab[BF.ravel()] = 1
    sface, sbary = (node_skin_map(nV, A["skin_nodes"], A["skin_face"], A["skin_bary"])
                    if "skin_nodes" in A else (-np.ones(nV, np.int64), np.zeros((nV, 3))))
    mid, wt, fib = _tet_muscles(st, A, embed, nT, TVc, TTc)
    TV, TT, flipped = transform_tets(T, TVc, TTc)
    if flipped:  # the skin triangles are reversed too (transform_mesh): so their barycentrics
        sbary = sbary[:, ::-1]
    vol = tetmesh.tet_volumes(TV, TT)
    mind = tetmesh.dihedral_angles(TV, TT).min(1)
    cd = {"volume": vol, "min_dihedral_deg": mind}
    if mid is not None:
        mid = np.asarray(mid, np.int64).reshape(nT, -1)
        wt = np.asarray(wt, np.float64).reshape(nT, -1)
        fib = rotate_directions(T, np.asarray(fib, np.float64).reshape(nT, -1, 3))
        fib[mid < 0] = 0.0
        cd.update(muscle_id=mid[:, 0], muscle_weight=wt[:, 0], fibre=fib[:, 0])
        for k in range(1, mid.shape[1]):
            cd.update({f"muscle_id_{k + 1}": mid[:, k], f"muscle_weight_{k + 1}": wt[:, k],
                       f"fibre_{k + 1}": fib[:, k]})
    pd = {"surface_label": lab, "skin_face": sface, "skin_bary": sbary}
    ref = st.put_bytes(tetmesh.vtu_bytes(TV, TT, pd, cd), "file", ".vtu")
    return ref, TV, TT, mid, sface, flipped


def _surface_meshes(st, T, *, skin, cranium, jaw, parts, tongue, ears, warnings):
    """The surfaces in the target frame (stem -> (V, F)); with the skin, the count of its
    self-intersecting triangles (a warning when not 0: where the skin crosses itself the
    collision repair does not converge). Returns ``(meshes, n_self_x)``."""
    meshes = {}
    n_self_x = None
    if skin is not None:
        SV, SF, _ = st.load_mesh(skin)
        meshes["skin"] = transform_mesh(T, SV, SF)
        n_self_x = int(self_intersecting_faces(SV, SF).sum())
        if n_self_x:
            warnings.append(f"the skin crosses itself at {n_self_x} triangles (eyelids, lips or "
                            "nostrils): the eyes and bones may cross it there")
    for stem, ref in (("cranium", cranium), ("jaw", jaw)):
        V, F, _ = st.load_mesh(ref)
        meshes[stem] = transform_mesh(T, V, F)
    P = st.load_arrays(parts)
    for key, stem in PART_FILES.items():
        if stem == "tongue" and tongue is not None:
            V, F, _ = st.load_mesh(tongue)
        elif f"{key}_V" in P:
            V, F = P[f"{key}_V"], P[f"{key}_F"]
        else:
            continue
        meshes[stem] = transform_mesh(T, V, F)
    if ears is not None:
        V, F, _ = st.load_mesh(ears)
        meshes["ears"] = transform_mesh(T, V, F)
    return meshes, n_self_x


def _joint_target(st, T, joint: Ref, sim) -> dict:
    """The jaw joint in the target frame: condyles mapped, the axis rotated (and reversed
    under a mirror, to keep the right-hand opening rule), the slide's direction mapped and
    its length scaled; angles do not scale."""
    J = dict(st.load_json(joint))
    for k in ("condyle_left", "condyle_right"):
        if k in J:
            J[k] = apply(T, J[k])[0].tolist()
    if "axis" in J:
        J["axis"] = rotate_directions(T, np.asarray(J["axis"], np.float64))[:].reshape(-1).tolist()
        if sim["det"] < 0:
            J["axis"] = (-np.asarray(J["axis"])).tolist()  # keep the right-hand opening rule
    if isinstance(J.get("slide"), dict):
        sl = dict(J["slide"])
        sl["direction"] = rotate_directions(T, np.asarray(sl["direction"], np.float64)).reshape(-1).tolist()
        sl["length"] = float(sl["length"]) * float(sim["scale"])  # a length scales, angles do not
        J["slide"] = sl
    J["frame"] = "target (the scan's own frame and units)"
    return J


def _muscle_files(st, T, muscles: Ref, muscle_surfaces: Ref, files: dict):
    """``model/muscles.json`` (a B-spline solid maps exactly under an affine map of its
    control points) and ``model/muscles/<name>.ply``, added to ``files``. Returns the
    muscle names."""
    M = st.load_json(muscles)
    names = [m["name"] for m in M["muscles"]]
    M2 = dict(M)
    M2["muscles"] = []
    for m in M["muscles"]:
        m2 = dict(m)
        L = np.asarray(m["control_points"], np.float64)
        m2["control_points"] = apply(T, L.reshape(-1, 3)).reshape(L.shape).tolist()
        M2["muscles"].append(m2)
    M2["frame"] = "target (the scan's own frame and units)"
    files["model/muscles.json"] = st.put_json(M2)
    MS = st.load_arrays(muscle_surfaces)
    for nm in names:
        if f"{nm}_V" in MS:
            V, F = transform_mesh(T, MS[f"{nm}_V"], MS[f"{nm}_F"])
            files[f"model/muscles/{nm}.ply"] = st.put_bytes(encode_ply(V, F), "mesh", ".ply")
    return names


def _model_json(ctx, *, T, s, files, nT, nV, mid, names, J, template, inputs, name,
                warnings) -> dict:
    """``model/model.json``: units, frames, transforms, files, counts, muscle names, the
    template's and the inputs' digests, the step version and code hash."""
    return {
        "format": "anatomorph model 1",
        "name": name,
        "units": "the scan's own units (1 canonical metre = scale units)",
        "scale": s,
        "frame": "target: the scan's own frame; canonical frame = +X forward, +Y up, +Z the "
                 "subject's right ear, metres at template size",
        "T_canonical_to_target": T.tolist(),
        "T_target_to_canonical": np.linalg.inv(T).tolist(),
        "files": sorted(files) + ["model/model.json"],
        "flesh": {"file": "model/flesh.vtu", "tets": nT, "nodes": nV,
                  "surface_labels": LABEL_NAMES,
                  "skin_mapping": "point data skin_face / skin_bary: the model/skin.ply triangle "
                                  "and barycentric coordinates of each skin node (-1: not a skin node)",
                  "muscle_data": mid is not None},
        "muscles": names,
        "jaw_joint": {k: J[k] for k in ("condyle_left", "condyle_right", "axis", "range_deg", "slide")
                      if k in J},
        "template": {k: v.digest for k, v in sorted((template or {}).items())},
        "inputs": {k: r.digest for k, r in inputs if r is not None},
        "provenance": {"step": ctx.step.name, "version": ctx.step.version,
                       "code": _code_hash(ctx.step.code)},
        "warnings": warnings,
    }


@step("export_model", 1)
def export_model(ctx, tets_npz: Ref, cranium: Ref, jaw: Ref, joint: Ref, parts: Ref,
                 muscles: Ref, muscle_surfaces: Ref, orientation: Ref, skin: Ref | None = None,
                 tongue: Ref | None = None, embed: Ref | None = None, ears: Ref | None = None,
                 template: dict | None = None, *, name: str = "") -> dict:
    """Write the model folder's artifacts (see the module docstring). ``tets_npz``: the
    flesh tets (remesh's NPZ, which carries ``muscle_id`` / ``weight`` / ``fibre``, or the
    volume morph's, whose template connectivity takes ``embed``); ``template``: the
    template's Refs (their digests go into ``model.json``); ``ears``: optional mesh of
    the ears/horns (already part of the flesh when remeshed together)."""

    st = ctx.store
    T, sim, warnings = _target_similarity(st, orientation)
    s = sim["scale"]
    flesh_ref, TV, TT, mid, sface, flipped = _flesh(st, T, tets_npz, embed)
    nT, nV = len(TT), len(TV)
    files = {"model/flesh.vtu": flesh_ref}
    meshes, n_self_x = _surface_meshes(st, T, skin=skin, cranium=cranium, jaw=jaw, parts=parts,
                                       tongue=tongue, ears=ears, warnings=warnings)
    for stem, (V, F) in meshes.items():
        files[f"model/{stem}.ply"] = st.put_bytes(encode_ply(V, F), "mesh", ".ply")
    J = _joint_target(st, T, joint, sim)
    files["model/joint.json"] = st.put_json(J)
    names = _muscle_files(st, T, muscles, muscle_surfaces, files)

    q = tetmesh.quality(TV, TT)
    report = {"tets": q, "flipped_orientation": flipped, "similarity_error": sim["error"],
              "scale": s, "warnings": warnings,
              "muscle_tets": int((mid[:, 0] >= 0).sum()) if mid is not None else 0,
              "skin_bound_nodes": int((sface >= 0).sum()),
              "skin_self_intersecting_triangles": n_self_x}
    files["model/report.json"] = st.put_json(report)
    inputs = (("tets_npz", tets_npz), ("cranium", cranium), ("jaw", jaw), ("joint", joint),
              ("parts", parts), ("muscles", muscles), ("muscle_surfaces", muscle_surfaces),
              ("orientation", orientation), ("skin", skin), ("tongue", tongue),
              ("embed", embed), ("ears", ears))
    model = _model_json(ctx, T=T, s=s, files=files, nT=nT, nV=nV, mid=mid,
                        names=names, J=J, template=template, inputs=inputs, name=name,
                        warnings=warnings)
    files["model/model.json"] = st.put_bytes(
        (json.dumps(_fmt(model), indent=2, sort_keys=True) + "\n").encode(), "json", ".json")
    ctx.log(f"{nT} tets ({q['n_inverted']} inverted, min dihedral "
            f"{q['min_dihedral_deg']['min']:.1f} deg), {len(files)} files, scale {s:.4g}")
    return files
