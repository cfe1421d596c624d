"""Picture of the analysis check: the face prior's frontal render of the oriented head with
the rule landmarks (red) and the face detector's points of the same names (green).

The ``analysis_preview`` step draws it from the ``analysis`` step's ``face`` artifact (the
detector's crop, its view and points), so the drawing is outside the check's cache key."""

from __future__ import annotations

import io

import numpy as np

from anatomorph.tasks.faceprior import render as rnd
from anatomorph.tasks.faceprior.core import MEDIAPIPE_INDEX, crop_from_arrays
from anatomorph.tasks.steps import step
from anatomorph.tasks.store import Ref


def check_png(prior, landmarks_canonical: dict, *, title: str = "", label: str = "landmark rules") -> bytes:
    """PNG bytes: the landmark model's render (the crop around the face) with both point
    sets (``label`` names the red one); a line joins the two points of each landmark.
    ``prior``: a face prior's answer (``crop``, ``crop_view``, ``landmarks_2d``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    view = prior.crop_view
    fig, ax = plt.subplots(figsize=(4.2, 4.6))
    ax.imshow(prior.crop, cmap="gray", vmin=0, vmax=255, extent=(0, view.size, view.size, 0))
    for name, idx in MEDIAPIPE_INDEX.items():
        if name not in landmarks_canonical:
            continue
        rule = rnd.view_to_image(np.asarray(landmarks_canonical[name], np.float64) @ view.R[:2].T, view)
        det = prior.landmarks_2d[idx]
        ax.plot([rule[0], det[0]], [rule[1], det[1]], "-", color="yellow", lw=0.8)
        ax.plot(*rule, "o", color="red", ms=3.5)
        ax.plot(*det, "o", color="lime", ms=3.0)
    ax.set_xlim(0, view.size)
    ax.set_ylim(view.size, 0)
    ax.set_axis_off()
    ax.set_title(title + f"\nred: {label}, green: face detector", fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, metadata={"Software": None})
    plt.close(fig)
    return buf.getvalue()


@step("analysis_preview", 1)
def analysis_preview(ctx, face: Ref, landmarks: Ref, report: Ref) -> dict:
    """``preview`` PNG: the analysis check's view with the landmarks and the detector's points."""
    prior = crop_from_arrays(ctx.store.load_arrays(face))
    lm = ctx.store.load_json(landmarks)
    conf = ctx.store.load_json(report)["confidence"]
    png = check_png(prior, {k: np.asarray(v, np.float64) for k, v in lm["canonical"].items()},
                    title=f"analysis confidence {conf:.2f}", label="landmarks")
    return {"preview": ctx.store.put_bytes(png, "png", "png")}
