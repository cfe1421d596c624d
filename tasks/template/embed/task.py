"""Cached ``template_embed`` step: the 41 muscles embedded in the flesh
tets, and the template skin bound to the tets' skin boundary. See
:mod:`tasks.template.embed.core`.

Outputs
-------
``embed``
    NPZ: ``muscle_id`` (t, K) int64 (index into the report's ``names``, -1 none),
    ``weight`` (t, K) volume fraction of that muscle in the tet, ``fibre`` (t, K, 3) unit
    fibre direction (rest), ``tet_muscle_volume`` (t,); the skin binding ``skin_tri``
    (s, 3) tet nodes and ``skin_tri_bary`` (s, 3) for every template skin vertex (skin
    vertex order; displacement of skin vertex i = sum_j bary[i, j] U[tri[i, j]]),
    ``skin_bind_dist`` (s,).
``report``
    JSON: ``names`` (muscle order), per-muscle tets / samples / inside fraction / volume,
    ``muscles_without_tets``, left/right embedded-volume asymmetry, binding figures.
"""

from __future__ import annotations

import time

import numpy as np

from anatomorph.tasks.steps import step
from anatomorph.tasks.store import Ref
from anatomorph.tasks.errors import InputError, MeshError
from anatomorph.tasks.template.embed import core
from anatomorph.tasks.geometry import vertex_normals

DEFAULT_SPACING_MM = 1.0
DEFAULT_MAX_PER_TET = 2
SKIN_LABEL = 1


def embed_all(TV, TT, bface, bface_label, muscles, skin_V, skin_F, *, spacing_mm, max_per_tet,
              tmirror=None, tet_mirror=None):
    """(arrays, report) of the step (shared with tests and benches; ``report["seconds"]``
    the wall-clock timings, which the step logs and does not store). ``tmirror`` /
    ``tet_mirror`` (template_tets, symmetric tets): make the embedding and the skin
    binding exactly mirror symmetric."""
    t0 = time.perf_counter()
    arrays, stats = core.embed_muscles(TV, TT, muscles, spacing=spacing_mm * 1e-3,
                                       max_per_tet=max_per_tet, tet_mirror=tet_mirror)
    mirror_stats = stats.pop("_mirror", None)
    t1 = time.perf_counter()
    bf = bface[bface_label == SKIN_LABEL]
    if len(bf) == 0:
        raise MeshError("no tet boundary face is labelled skin")
    VN = vertex_normals(skin_V, skin_F)
    tri, bary, dist, n_re = core.bind_surface(TV, bf, skin_V, VN=VN)
    n_mb = None
    if tmirror is not None:
        tri, bary, dist, n_mb = core.mirror_binding(tri, bary, dist, skin_V, TV, tmirror, bf, VN=VN)
    arrays.update(skin_tri=tri, skin_tri_bary=bary, skin_bind_dist=dist)
    names = [m.name for m in muscles]
    asym = {}
    for nm in names:
        if nm.endswith("_left") and nm[:-5] + "_right" in stats:
            a, b = stats[nm]["embedded_volume_m3"], stats[nm[:-5] + "_right"]["embedded_volume_m3"]
            asym[nm[:-5]] = abs(a - b) / max(a, b, 1e-300)
    report = {
        "names": names,
        "max_per_tet": int(max_per_tet),
        "spacing_mm": spacing_mm,
        "muscles": stats,
        "muscles_without_tets": [n for n in names if stats[n]["tets"] == 0],
        "tets_with_muscle": int((arrays["muscle_id"][:, 0] >= 0).sum()),
        "n_tets": int(len(TT)),
        "left_right_volume_asymmetry": asym,
        "skin_binding": {"n_vertices": int(len(skin_V)), "max_dist_m": float(dist.max()),
                         "p99_dist_m": float(np.percentile(dist, 99)),
                         "rebound_by_normal": n_re, "mirrored": n_mb},
        "mirror": mirror_stats or {"symmetrized": False},
        "seconds": {"embed": round(t1 - t0, 3), "bind": round(time.perf_counter() - t1, 3)},
    }
    return arrays, report


@step("template_embed", 2)
def template_embed(ctx, tets_npz: Ref, muscles: Ref, skin: Ref, *,
                   spacing_mm: float = DEFAULT_SPACING_MM,
                   max_per_tet: int = DEFAULT_MAX_PER_TET) -> dict:
    """Per-tet muscles and fibres, and the skin-to-tets binding (canonical metres)."""
    A = ctx.store.load_arrays(tets_npz)
    ms = core.muscles_from_json(ctx.store.load_json(muscles))
    V, F, _ = ctx.store.load_mesh(skin)
    try:
        arrays, report = embed_all(A["TV"], A["TT"], A["bface"], A["bface_label"], ms, V, F,
                                   spacing_mm=spacing_mm, max_per_tet=max_per_tet,
                                   tmirror=A["tmirror"] if "tmirror" in A else None,
                                   tet_mirror=A["tet_mirror"] if "tet_mirror" in A else None)
    except MeshError as e:
        raise InputError(f"template tets {tets_npz}", str(e)) from e
    seconds = report.pop("seconds")   # timings are logged, never stored: same inputs, same bytes
    ctx.log(f"{report['tets_with_muscle']}/{report['n_tets']} tets hold muscle; "
            f"{len(report['muscles_without_tets'])} muscles without tets; embed "
            f"{seconds['embed']:.1f} s, bind {seconds['bind']:.1f} s")
    return {"embed": ctx.store.put_arrays(**arrays), "report": ctx.store.put_json(report)}
