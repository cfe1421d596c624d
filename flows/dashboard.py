"""``anatomorph dashboard`` and the Prefect artifacts every orchestrated target run publishes.

The dashboard is a full Prefect server with its UI on 127.0.0.1 (:class:`flows._runtime.
LocalServer` with ``ui=True``), its SQLite database under ``$ANATOMORPH_STATE/dashboard/``
(never in the source tree). It stays in the foreground until Ctrl-C. Runs report to it
when ``PREFECT_API_URL`` points at its API (the command prints the line to export).

Artifacts (:func:`publish_target_artifacts`), attached to the target's ``build-model``
flow run after it finished (only for runs orchestrated by Prefect — a run answered from
the cache alone has no flow run to attach them to):

* ``<name>-summary`` (markdown): status, input, quality figures (orientation confidence,
  low-confidence landmarks, watertight, head cut, clean-up counts) and an inline preview
  image of the head (front and side views, landmarks marked);
* ``<name>-steps`` (table): every step, ran or reused, seconds, why it ran;
* ``<name>-preview`` (image): the same preview as a data URI.

Keys are lowercase letters, digits and dashes (Prefect's rule), from the target name.
"""

from __future__ import annotations

import base64
import io
import json
import logging
import os
import re
import signal
import sys
import time
from pathlib import Path
from typing import Any, Mapping

log = logging.getLogger("anatomorph")

DEFAULT_PORT = 4200


def artifact_key(name: str, what: str) -> str:
    """A valid Prefect artifact key (lowercase letters, digits, dashes)."""
    base = re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-") or "target"
    return f"{base[:60]}-{what}"


# -- the preview image -----------------------------------------------------------------

def preview_png(V, F, landmarks: Mapping[str, Any] | None = None, *, orientation: Mapping[str, Any] | None = None,
                size: int = 260, max_faces: int = 40000) -> bytes:
    """A small PNG: the head from the front and from the side (in the canonical frame when
    ``orientation`` has ``T_target_to_canonical``), Lambert-shaded, landmarks in red."""
    import numpy as np

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection

    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    L = np.asarray([v for v in (landmarks or {}).values()], dtype=np.float64).reshape(-1, 3)
    T = (orientation or {}).get("T_target_to_canonical")
    if T is not None:
        T = np.asarray(T, dtype=np.float64)
        V = V @ T[:3, :3].T + T[:3, 3]
        if len(L):
            L = L @ T[:3, :3].T + T[:3, 3]
    if len(F) > max_faces:  # big scans: an even subset of faces is enough at this size
        F = F[np.linspace(0, len(F) - 1, max_faces).astype(np.int64)]
    tri = V[F]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-30
    # canonical frame (tasks/target/orient): +X forward through the nose, +Y up, +Z right ear.
    # (title, horizontal axis, its sign on screen, depth axis towards the viewer)
    views = [("front", 2, -1.0, 0), ("right side", 0, 1.0, 2)]
    fig, axes = plt.subplots(1, 2, figsize=(2 * size / 100, size / 100), dpi=100)
    for ax, (title, a, sgn, depth) in zip(axes, views):
        P2 = np.c_[sgn * V[:, a], V[:, 1]]
        facing = n[:, depth]
        keep = np.flatnonzero(facing > 0)
        keep = keep[np.argsort(tri[keep][:, :, depth].mean(axis=1), kind="stable")]
        shade = 0.25 + 0.7 * np.clip(facing[keep], 0, 1)
        ax.add_collection(PolyCollection(P2[F[keep]], facecolors=np.c_[shade, shade * 0.93, shade * 0.85],
                                         edgecolors="none", antialiased=False))
        if len(L):
            near = L[:, depth] > np.percentile(V[:, depth], 40)
            ax.plot(sgn * L[near, a], L[near, 1], "o", ms=2.5, color="#d00")
        lo, hi = P2.min(0), P2.max(0)
        c, r = (lo + hi) / 2, (hi - lo).max() / 2 * 1.05
        ax.set_xlim(c[0] - r, c[0] + r)
        ax.set_ylim(c[1] - r, c[1] + r)
        ax.set_aspect("equal")
        ax.axis("off")
        ax.set_title(title, fontsize=8)
    fig.subplots_adjust(0, 0, 1, 0.92, 0.02, 0)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def _data_uri(png: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(png).decode()


# -- the artifacts ---------------------------------------------------------------------

def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


#: clean-up counts shown in the summary (report.json has them all)
_CLEAN_FIGURES = ("input_faces", "faces", "components", "small_components", "holes_closed",
                  "degenerate_faces", "open_boundary_edges")


def summary_markdown(report: Mapping[str, Any], preview: bytes | None = None, *,
                     low_confidence: float = 0.3) -> str:
    """The markdown summary of one target run (from its ``report.json`` contents)."""
    steps = report.get("steps", [])
    ran = [s["step"] for s in steps if s["status"] == "ran"]
    conf = report.get("landmark_confidence") or {}
    low = sorted(k for k, v in conf.items() if v < low_confidence)
    ori = report.get("orientation") or {}
    clean = report.get("clean") or {}
    hc = report.get("headcut") or {}
    lines = [
        f"# anatomorph: {report.get('name', '')}",
        "",
        f"input `{report.get('input', '')}` — {len(steps)} steps, {len(ran)} ran, "
        f"{len(steps) - len(ran)} reused from the cache, {report.get('seconds', 0):.1f} s",
        "",
    ]
    if preview:
        lines += [f"![preview of {report.get('name', '')}]({_data_uri(preview)})", ""]
    lines += [
        "| quality figure | value |",
        "|---|---|",
        f"| orientation confidence | {_fmt(ori.get('confidence', '-'))} |",
        f"| scale to template | {_fmt(ori.get('scale_to_template', '-'))} |",
        f"| landmarks below confidence {low_confidence} | {len(low)}{': ' + ', '.join(low) if low else ''} |",
        f"| lowest landmark confidence | {_fmt(min(conf.values())) if conf else '-'} |",
        f"| watertight after clean-up | {_fmt(clean.get('watertight', '-'))} |",
        f"| head cut below the neck | {_fmt(hc.get('cut', '-'))} |",
    ]
    for k in _CLEAN_FIGURES:
        if isinstance(clean.get(k), (int, float)):
            lines.append(f"| clean-up: {k.replace('_', ' ')} | {_fmt(clean[k])} |")
    lines += ["", "Step timings and cache reuse: the `-steps` table artifact; every file: the run's "
              "`report.html` in the output folder."]
    return "\n".join(lines) + "\n"


def steps_table(report: Mapping[str, Any]) -> list[dict[str, Any]]:
    return [{"step": s["step"], "status": s["status"], "seconds": round(float(s["seconds"]), 3),
             "why": s.get("why", "")} for s in report.get("steps", [])]


def _preview_for(store, outs: Mapping[str, Any]) -> bytes | None:
    try:
        V, F = store.load_mesh(outs["head"])[:2]
        lm = store.load_json(outs["landmarks"]) if "landmarks" in outs else {}
        lm = lm.get("landmarks", lm) if isinstance(lm, dict) else {}
        pts = {k: v for k, v in lm.items() if isinstance(v, (list, tuple)) and len(v) == 3}
        ori = store.load_json(outs["orientation"]) if "orientation" in outs else None
        return preview_png(V, F, pts, orientation=ori)
    except Exception as e:  # a preview must never fail a finished run
        log.info("  (no preview image: %s: %s)", type(e).__name__, e)
        return None


def publish_target_artifacts(flow_run_id: str, report: Mapping[str, Any], store=None,
                             outs: Mapping[str, Any] | None = None) -> list[str]:
    """Attach the summary, step table and preview artifacts to the flow run
    ``flow_run_id`` on the configured Prefect API; returns their keys. Best effort:
    a failure is logged, never raised (the run itself succeeded)."""
    if not flow_run_id:
        return []
    try:
        return _publish(flow_run_id, report, store, outs or {})
    except Exception as e:
        log.info("  (could not publish the Prefect artifacts: %s: %s)", type(e).__name__, e)
        return []


def _publish(flow_run_id: str, report: Mapping[str, Any], store, outs: Mapping[str, Any]) -> list[str]:
    from uuid import UUID

    from prefect.client.orchestration import get_client
    from prefect.client.schemas.actions import ArtifactCreate

    name = str(report.get("name", "target"))
    png = _preview_for(store, outs) if store is not None and "head" in outs else None
    items = [
        ArtifactCreate(key=artifact_key(name, "summary"), type="markdown",
                       description=f"anatomorph quality summary of {name}",
                       data=summary_markdown(report, png), flow_run_id=UUID(str(flow_run_id))),
        ArtifactCreate(key=artifact_key(name, "steps"), type="table",
                       description=f"steps of {name}: ran or reused from the cache, seconds, why",
                       data=json.dumps(steps_table(report)), flow_run_id=UUID(str(flow_run_id))),
    ]
    if png:
        items.append(ArtifactCreate(key=artifact_key(name, "preview"), type="image",
                                    description=f"preview of {name}", data=_data_uri(png),
                                    flow_run_id=UUID(str(flow_run_id))))
    from anatomorph.flows._runtime import prefect_api

    with prefect_api(), get_client(sync_client=True) as client:  # the API the run reported to
        for a in items:
            client.create_artifact(a)
    return [a.key for a in items]


# -- the dashboard command -------------------------------------------------------------

def dashboard_database() -> Path:
    from anatomorph.flows._runtime import state_dir

    return state_dir() / "dashboard" / "prefect.db"


def start_dashboard(port: int | None = DEFAULT_PORT):
    """Start the dashboard server (UI + API + services); returns the running
    :class:`~flows._runtime.LocalServer` (``.url`` the API, ``.ui_url`` the UI)."""
    from anatomorph.flows._runtime import LocalServer

    srv = LocalServer(ui=True, port=port, database=dashboard_database(), log_name="dashboard.log")
    srv.start()
    return srv


def cmd_dashboard(args) -> int:
    """``anatomorph dashboard``: run the dashboard in the foreground until Ctrl-C."""
    import socket

    from anatomorph.tasks.errors import AnatomorphError

    port = args.port
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            raise AnatomorphError(f"port {port} on 127.0.0.1 is in use (another dashboard?); "
                                  "choose another with --port") from None
    print(f"anatomorph: starting the dashboard (Prefect server and UI), state in {dashboard_database().parent}",
          file=sys.stderr, flush=True)
    srv = start_dashboard(port)
    print(f"dashboard: {srv.ui_url}\n"
          f"point runs at it (in the shell that runs anatomorph):\n"
          f"  export PREFECT_API_URL={srv.url}\n"
          f"then `anatomorph run|batch|serve ...` report there (each target a flow run with its artifacts).\n"
          f"server log: {srv.log_path}\n"
          f"Ctrl-C stops the dashboard.", flush=True)
    stop = {"now": False}

    def _term(signum, frame):
        stop["now"] = True

    old = signal.signal(signal.SIGTERM, _term)
    try:
        while not stop["now"]:
            if srv.proc is None or srv.proc.poll() is not None:
                raise AnatomorphError(f"the dashboard server exited; see {srv.log_path}")
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, old)
        print("dashboard: stopping", file=sys.stderr, flush=True)
        srv.stop()
    return 0


def add_parser(sub, parents) -> None:
    """The ``dashboard`` sub-command (called from :func:`flows.cli.build_parser`)."""
    d = sub.add_parser("dashboard", parents=parents, help="run the local Prefect dashboard (UI) on 127.0.0.1",
                       description="Start a local Prefect server and its UI on 127.0.0.1 (SQLite state under "
                                   "$ANATOMORPH_STATE/dashboard, never in the source tree) and keep it running "
                                   "until Ctrl-C. Point runs at it with PREFECT_API_URL (printed); every "
                                   "target run then shows as a flow run with a quality summary, a preview "
                                   "image and a table of step timings and cache reuse (its Artifacts tab).")
    d.add_argument("--port", type=int, default=int(os.environ.get("ANATOMORPH_DASHBOARD_PORT", DEFAULT_PORT)),
                   help=f"port on 127.0.0.1 (default {DEFAULT_PORT})")
    d.set_defaults(func=cmd_dashboard)
