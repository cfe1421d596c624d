"""Cached ``curves`` step (§7): the feature curves of a target, found in the
canonical frame with the same code as the template's, reported in the target's own frame
and units. Its pictures (Fig. 9 front/side, Fig. 8 2D transfer) are drawn by the
``curves_preview`` step (tasks/previews/curves.py) from these artifacts."""

from __future__ import annotations

import numpy as np

from anatomorph.tasks.steps import step
from anatomorph.tasks.store import Ref
from anatomorph.tasks.geometry import apply_transform
from anatomorph.tasks.featurecurves import core
from anatomorph.tasks.errors import InputError, MeshError


def _with_points(curves: dict, T_c2t) -> dict:
    out = {}
    for k, c in curves.items():
        cc = dict(c)
        cc["points"] = apply_transform(T_c2t, np.asarray(c["canonical"])).tolist()
        out[k] = cc
    return out


def apply_edit(V, F, edited: dict, T_t2c, *, name: str = "curves.json") -> dict:
    """A user-edited curves artifact, validated against the target mesh (target frame):
    ``InputError(name, ...)`` naming the curve and point; canonical re-derived from points."""
    try:
        cj = core.validate_curves(V, F, edited, core.CURVE_NAMES)
    except MeshError as e:
        raise InputError(name, str(e)) from None
    for k, c in cj["curves"].items():
        fa, B = np.asarray(c["face"], np.int64), np.asarray(c["bary"], np.float64)
        Pm = np.einsum("kj,kjd->kd", B, V[F[fa]])          # exactly on the mesh
        c["points"] = Pm.tolist()
        c["canonical"] = apply_transform(T_t2c, Pm).tolist()
        c.setdefault("source", "user")
    return cj


@step("curves", 1)
def curves(ctx, mesh: Ref, orientation: Ref, landmarks: Ref, template_curves: Ref,
           template_image: Ref, image_system: Ref, edited: Ref | None = None, *,
           min_hit: float = 0.6, max_length_ratio: float = 2.5) -> dict:
    """``curves`` artifact (target: ``points`` in the target frame, ``canonical``, ``face``,
    ``bary``, ``source``), ``report`` JSON (per curve points, length, source, confidence;
    warnings for curves not found) and, when the curves were found (not ``edited``),
    ``transfer`` JSON (the 2D image transfer, for the Fig. 8 preview). With ``edited`` (a
    user-edited curves artifact) that one is validated and used.
    ``min_hit``: least fraction of a transferred hard curve's rays that must hit the head;
    ``max_length_ratio``: a curve longer than this times the template's (or shorter than
    its inverse) is omitted with a warning (a sign of misplaced landmarks)."""
    V, F, _ = ctx.store.load_mesh(mesh)
    o = ctx.store.load_json(orientation)
    lmj = ctx.store.load_json(landmarks)
    Vc = apply_transform(o["T_target_to_canonical"], V)
    L = {k: np.asarray(v, np.float64) for k, v in lmj["canonical"].items()}
    out: dict[str, Ref] = {}
    transfer = None
    if edited is not None:
        cj = apply_edit(V, F, ctx.store.load_json(edited), o["T_target_to_canonical"])
        C = cj["curves"]
        report = {k: {"points": len(c["points"]), "source": c.get("source", "user"),
                      "length": float(np.linalg.norm(np.diff(np.asarray(c["points"]), axis=0), axis=1).sum()),
                      "confidence": 1.0} for k, c in C.items()}
        warn = {}
    else:
        tc = ctx.store.load_json(template_curves)["curves"]
        image = ctx.store.load_json(template_image)
        system = core.image_system_from_arrays(ctx.store.load_arrays(image_system))
        try:
            Cc, report, warn, transfer = core.detect_curves(Vc, F, L, tc, image, system,
                                                            confidence=lmj.get("confidence"),
                                                            min_hit=min_hit,
                                                            length_ratio=(1.0 / max_length_ratio,
                                                                          max_length_ratio))
        except MeshError as e:
            raise InputError("head mesh", str(e)) from None
        C = _with_points(Cc, o["T_canonical_to_target"])
        s = float(np.linalg.det(np.asarray(o["T_canonical_to_target"])[:3, :3])) ** (1 / 3)
        for k, r in report.items():
            r["length"] = r.pop("length_canonical_m") * s
    for k, why in sorted(warn.items()):
        ctx.log(f"curve {k} omitted: {why}")
    out["curves"] = ctx.store.put_json({"frame": "target (points: the scan's own frame and units; "
                                                 "canonical: canonical frame)", "curves": C})
    out["report"] = ctx.store.put_json({"curves": report, "warnings": warn})
    if transfer is not None:
        out["transfer"] = ctx.store.put_json(transfer)
    return out
