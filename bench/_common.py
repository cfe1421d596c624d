"""Shared helpers of the bench scripts.

* :data:`SHARED_DATA` -- the development heads (``shared/data`` beside the checkout, else
  /work/shared/data; a bench skips them when neither exists).
* :func:`sources_dir` -- the pinned source wheels (anny, myo-sim, mediapipe): ``sources/``
  of the cache root (``$ANATOMORPH_CACHE``, else the checkout's ``cache/``), so a bench
  run from a worktree finds them with ``ANATOMORPH_CACHE=<a cache>``.

* :func:`surface_template` -- the template artifacts the per-target chain up to the
  surface morph needs (skin, landmarks, parts, curves + 2D image system, surface system),
  resolved from a store (computed in direct mode only if missing).
* :func:`target_chain` -- the per-target steps of ``flows/build_model.py`` from ``ingest``
  to ``surface_morph`` (the same step functions, the same wiring, person's edits
  included), run in direct mode; returns the Refs and the step events (seconds,
  ran/reused: what ``report.json`` shows).
* :func:`template_store` -- a fresh store that already holds the template (the step
  records and output objects of the shared store hard-linked in), so a bench measures
  per-target work on an empty per-target cache without rebuilding the template.

Why not ``model_steps`` itself: ``flows/build_model.py`` resolves the *whole* template at
the curves stage (also with ``--until surface_morph``), so a template step whose code just
changed (another engineer editing tasks/template/tets) would make every bench rebuild the
flesh tets first. The chain below calls only the template steps the surface morph
depends on; every per-target step is the real one.
"""

from __future__ import annotations

import os
import resource
import shutil
import sys
import time
from pathlib import Path
from typing import Any, Mapping

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from anatomorph.tasks.steps import FileInput, NeedsCompute, RunEvent, resolving, run_context  # noqa: E402
from anatomorph.tasks.store import Ref, Store  # noqa: E402

#: the development heads: ``shared/data`` beside the checkout, else /work/shared/data
SHARED_DATA = ROOT.parent / "shared" / "data"
if not SHARED_DATA.exists():
    SHARED_DATA = Path("/work/shared/data")

#: per-target steps of the chain, in order
TARGET_STEPS = ("ingest", "clean", "headcut", "levelset", "orient", "curvature", "landmarks",
                "landmarks_edit", "curves", "curves_edit", "surface_morph")


def sources_dir() -> Path:
    """``sources/`` of the cache root (tasks/store.py ``default_root``)."""
    from anatomorph.tasks.store import default_root

    return default_root() / "sources"


def peak_mb() -> float:
    """The process's peak resident set (VmHWM), MB."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return float(line.split()[1]) / 1e3
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3


def load() -> str:
    """``uptime``-style load averages."""
    try:
        a = os.getloadavg()
        return f"load average {a[0]:.2f}, {a[1]:.2f}, {a[2]:.2f} ({os.cpu_count()} CPUs)"
    except OSError:
        return "load average n/a"


def _template_calls(params: Mapping[str, Mapping[str, Any]] | None = None) -> dict[str, Ref]:
    from anatomorph.flows.build_template import template_params, template_steps

    return template_steps(template_params(params or {}), surface_only=True)


def surface_template(store: Store, params=None) -> tuple[dict[str, Ref], list[RunEvent]]:
    """The template Refs the chain needs; resolve mode first, direct mode if a step is
    missing (e.g. the surface system after a code change: seconds)."""
    try:
        with resolving(store, "template") as rc:
            return _template_calls(params), rc.events
    except NeedsCompute as e:
        print(f"[template] {e.step} must be computed ({e.why}); computing", flush=True)
    with run_context(store, "template", mode="direct") as rc:
        return _template_calls(params), rc.events


def target_chain(store: Store, scan: str | Path, *, slot: str, params=None, edits=None
                 ) -> tuple[dict[str, Ref], list[RunEvent]]:
    """``ingest`` ... ``surface_morph`` of one scan: ``flows/build_model.py``'s
    ``model_steps(..., until="surface_morph")`` in direct mode. ``edits``:
    {"landmarks"|"curves": path of an edited JSON}. Returns (refs, events); the events
    include the template steps (reused hits)."""
    from anatomorph.flows.build_model import model_steps

    edits = {k: FileInput.of(v) for k, v in (edits or {}).items()}
    with run_context(store, slot, mode="direct") as rc:
        out = model_steps(FileInput.of(scan), params or {}, edits, until="surface_morph")
    refs = dict(out, surface_report=out.get("surface_report"))
    return refs, rc.events


def step_seconds(events, steps=TARGET_STEPS) -> dict[str, float]:
    out: dict[str, float] = {}
    for e in events:
        if e.step in steps:
            out[e.step] = out.get(e.step, 0.0) + e.seconds
    return out


def template_store(root: str | Path, src: Store | None = None, params=None) -> tuple[Store, dict]:
    """A store at ``root`` holding only the template (hard links of the shared store's
    records and objects for the steps :func:`surface_template` needs; the sources
    folder is symlinked). Returns (store, {step: recorded build seconds})."""
    src = src or Store()
    _, events = surface_template(src, params)
    dst = Store(root)
    for d in (dst.objects, dst.records, dst.locks):
        d.mkdir(parents=True, exist_ok=True)
    if (src.root / "sources").exists() and not (dst.root / "sources").exists():
        (dst.root / "sources").symlink_to(src.root / "sources", target_is_directory=True)
    build_s = {}
    for e in events:
        rp, rec = src.record_path(e.key), src.read_record(e.key)
        build_s[e.step] = build_s.get(e.step, 0.0) + float(rec.get("seconds", 0.0))
        for r in list(rec["outputs"].values()):
            _link(src.path(r), dst.path(r))
        _link(rp, dst.record_path(e.key))
    return dst, build_s


def _link(a: Path, b: Path) -> None:
    if b.exists():
        return
    b.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(a, b)
    except OSError:
        shutil.copy2(a, b)


class Timer:
    def __enter__(self):
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.s = time.perf_counter() - self.t0
