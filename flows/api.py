"""The Python API: what the CLI, the batch workers and the served deployment call.

Each function runs the same DAG the command of the same name runs, against the same
content-addressed cache, and publishes into the same output folders::

    import anatomorph

    res = anatomorph.build_model("scan.ply", "out", params={"clean": {"min_area_rel": 1e-7}})
    res.folder, res.report["analysis"], res.warnings
    anatomorph.rerun(res.folder)                 # after editing landmarks.json / curves.json
    anatomorph.simulate(res.folder, "smile")     # -> Result of the simulation folder
    anatomorph.rig(res.folder)                   # -> the blendshape rig, res.folder/rig/
    anatomorph.batch("scans/", "out", jobs=2)    # -> the batch summary (summary.json)
    anatomorph.build_template()                  # -> the template's artifact references

Errors the user can fix raise :class:`anatomorph.tasks.errors.AnatomorphError` (one line
naming the file and what is wrong); the CLI turns them into exit code 2. Progress goes to
stderr, one line per step, as on the command line.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

#: user-facing files of a target run: file name -> output of the flow
TARGET_FILES = {"clean.ply": "clean", "head.ply": "head", "levelset.npz": "levelset",
                "landmarks.json": "landmarks", "orientation.json": "orientation",
                "curves.json": "curves", "curves.png": "curves_preview",
                "curves_2d.png": "curves_preview_2d", "surface.ply": "surface",
                "surface.png": "surface_preview", "analysis.png": "analysis_preview"}

#: the stages ``until`` may name (the run stops after it)
STAGES = ("landmarks", "curves", "surface_morph", "volume_morph", "export_model")


@dataclasses.dataclass(frozen=True)
class Result:
    """What one run published.

    ``folder``: the output folder; ``report``: its report.json; ``warnings``: the
    analysis warnings (a result with any needs a person's look); ``needs_review``: the
    analysis confidence was below the gate and the run went on because it was told to;
    ``paths``: every published file by its name relative to ``folder``.
    """

    name: str
    folder: Path
    report: dict
    warnings: list[str]
    needs_review: bool
    paths: dict[str, Path]
    seconds: float


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _echo_event(ev) -> None:
    why = f"  ({ev.why})" if ev.why and ev.status == "reused" else ""
    _say(f"  {ev.step:<10} {ev.status:<8} {ev.seconds:8.3f} s{why}")


def parse_set(items: Sequence[str]) -> dict[str, dict]:
    """``["clean.min_area_rel=1e-7", ...]`` -> ``{"clean": {"min_area_rel": 1e-7}}``
    (VALUE is JSON, else a plain string)."""
    from anatomorph.tasks.errors import AnatomorphError

    out: dict[str, dict] = {}
    for item in items or []:
        key, sep, raw = item.partition("=")
        stepname, dot, param = key.partition(".")
        if not sep or not dot or not stepname or not param:
            raise AnatomorphError(f"--set takes STEP.PARAM=VALUE, got {item!r}")
        try:
            val = json.loads(raw)
        except ValueError:
            val = raw
        out.setdefault(stepname, {})[param] = val
    return out


def check_params(params: Mapping[str, Mapping[str, Any]], steps) -> None:
    """Every ``{step: {param: value}}`` names a step of ``steps`` and one of its
    keyword-only parameters; else one line naming the choices."""
    from anatomorph.tasks.errors import AnatomorphError

    by_name = {s.name: s for s in steps}
    for sname, kv in params.items():
        if sname not in by_name:
            raise AnatomorphError(f"--set: unknown step {sname!r} (steps: {', '.join(by_name)})")
        sig = by_name[sname].signature.parameters
        for k in kv:
            if k not in sig or sig[k].kind is not sig[k].KEYWORD_ONLY:
                opts = [n for n, p in sig.items() if p.kind is p.KEYWORD_ONLY]
                raise AnatomorphError(f"--set: step {sname!r} has no parameter {k!r} "
                                      f"(parameters: {', '.join(opts) or 'none'})")


def resolve_params(template: str, params: Mapping[str, Mapping[str, Any]] | None, steps) -> dict:
    """The ``template`` profile's settings with ``params`` on top, checked against
    ``steps`` and the template's steps, restricted to those steps."""
    from anatomorph.flows.build_template import TEMPLATE_STEPS, profile_params

    allowed = tuple(steps) + tuple(s for s in TEMPLATE_STEPS if s not in steps)
    user = {k: dict(v) for k, v in (params or {}).items()}
    check_params(user, allowed)
    names = {s.name for s in allowed}
    return {k: v for k, v in profile_params(template, user).items() if k in names}


def _store(cache: str | Path | None):
    from anatomorph.tasks.store import Store

    return Store(cache) if cache else Store()


def _check_until(until: str | None) -> None:
    from anatomorph.tasks.errors import AnatomorphError

    if until is not None and until not in STAGES:
        raise AnatomorphError(f"until={until!r}: not a stage (stages: {', '.join(STAGES)})")


def _report(name: str, scan: str, fr, store, outs: dict) -> dict:
    o = store.load_json(outs["orientation"])
    rep = {
        "name": name,
        "input": scan,
        "orchestrated_by_prefect": fr.orchestrated,
        "seconds": round(fr.seconds, 3),
        "steps": [{"step": e.step, "status": e.status, "seconds": round(e.seconds, 4),
                   "why": e.why, "outputs": e.outputs, **({"timings": e.timings} if e.timings else {})}
                  for e in fr.events],
        "clean": store.load_json(outs["clean_report"]),
        "headcut": store.load_json(outs["headcut_report"]),
        "orientation": {"confidence": o["confidence"], "scale_to_template": o["scale"],
                        "nose_tip": o["nose_tip"], "symmetry_plane_normal": o["plane_normal"]},
        "landmark_confidence": store.load_json(outs["landmarks"])["confidence"],
        **({"analysis": store.load_json(outs["analysis_report"])} if outs.get("analysis_report") else {}),
        **{k: store.load_json(outs[r]) for k, r in (("curves", "curves_report"), ("surface_morph", "surface_report"),
                                                     ("volume_morph", "volume_report"),
                                                     ("collisions", "collisions_report"),
                                                     ("ears_horns", "ears_horns_report"),
                                                     ("remesh", "remesh_report")) if outs.get(r) is not None},
    }
    # each step's own timings (kept out of its artifacts, so its bytes are the same every run)
    for e in fr.events:
        if e.timings and isinstance(rep.get(e.step), dict):
            rep[e.step] = {**rep[e.step], "timings_s": e.timings}
    return rep


def _run(flow_obj, kwargs: dict, name: str, scan_label: str, files: Mapping[str, str], *,
         out: str | Path, cache, orchestrate: str, preflight: Callable[[], None] | None = None,
         scan_digest: str = "", kind: str = "run") -> Result:
    """Run one target's flow, publish its files and report into ``out/<name>``."""
    from anatomorph.flows.outdir import find_edits, write_run_record
    from anatomorph.flows.runner import run_flow
    from anatomorph.tasks.target.export.publish import publish, safe_name

    store = _store(cache)
    out_name = safe_name(name)
    folder = Path(out) / out_name
    edits = find_edits(folder, scan_digest)
    kwargs = {**kwargs, "edits": edits}
    _say(f"anatomorph: {out_name} ({scan_label}); cache {store.root}")
    if edits:
        _say(f"anatomorph: using the edited {', '.join(sorted(edits))} in {folder}")
    fr = run_flow(flow_obj, kwargs, store=store, slot=f"{out_name}", orchestrate=orchestrate,
                  on_event=_echo_event, preflight=preflight)
    outs = fr.outputs
    report = _report(out_name, scan_label, fr, store, outs)
    edit_reps = {k: store.load_json(r) for k, r in sorted((outs.get("edit_reports") or {}).items())}
    report["edited"] = {k: r["edited"] for k, r in edit_reps.items()}
    report["edit_notes"] = {k: r["notes"] + ([] if r["edited"] else ["edited: nothing, nothing re-run"])
                            for k, r in edit_reps.items()}
    for k, r in edit_reps.items():
        for n in report["edit_notes"][k]:
            _say(f"anatomorph: {k}: {n}")
    an = report.get("analysis") or {}
    for w in an.get("warnings", []):
        what = "needs review" if an.get("needs_review") else "warning"
        _say(f"anatomorph: WARNING: {out_name} {what}: {w}")
    # a file that changes nothing is no edit: later runs treat it as anatomorph's own
    in_force = {k: v for k, v in edits.items() if k not in edit_reps or edit_reps[k]["edited"]}
    # an edited file stays as the person wrote it (the store has the applied version)
    keep = {f for f, key in files.items() if key in edits}
    dest = publish(store, out, out_name,
                   {**{fname: outs[key] for fname, key in files.items()
                       if fname not in keep and outs.get(key) is not None},
                    **dict(outs.get("model_files") or {})},
                   report)
    write_run_record(dest, scan=scan_label, scan_digest=scan_digest, name=out_name,
                     params=kwargs.get("params", {}), edits=in_force, kind=kind, until=kwargs.get("until"))
    if fr.flow_run_id:  # a Prefect flow run: the dashboard gets its summary, preview, step table
        from anatomorph.flows.dashboard import publish_target_artifacts

        publish_target_artifacts(fr.flow_run_id, report, store, outs)
    n_reused = sum(e.status == "reused" for e in fr.events)
    how = "Prefect" if fr.orchestrated else "cache only, no orchestration needed"
    _say(f"anatomorph: done in {fr.seconds:.2f} s: {len(fr.events) - n_reused} steps ran, "
         f"{n_reused} reused ({how})")
    return Result(name=out_name, folder=Path(dest), report=report, warnings=list(an.get("warnings", [])),
                  needs_review=bool(an.get("needs_review")), paths=_published(Path(dest)),
                  seconds=round(fr.seconds, 3))


def _published(folder: Path) -> dict[str, Path]:
    return {p.relative_to(folder).as_posix(): p for p in sorted(folder.rglob("*"))
            if p.is_file() and not p.name.startswith(".")}


def build_model(scan: str | Path, out: str | Path = "out", *, template: str = "default",
                params: Mapping[str, Mapping[str, Any]] | None = None, until: str | None = None,
                name: str | None = None, cache: str | Path | None = None,
                orchestrate: str = "auto") -> Result:
    """Build the model of one head mesh into ``out/<name>`` (``anatomorph run``).

    ``params``: ``{step: {parameter: value}}`` over the ``template`` profile (``default``
    or ``coarse``); ``until``: stop after that stage (:data:`STAGES`); ``name``: the
    output name (default: the file name without extension); ``cache``: the artifact
    cache folder (default as for the CLI); ``orchestrate``: ``"auto"`` (Prefect only when
    something must be computed) or ``"always"``.
    """
    from anatomorph.flows.build_model import STEPS, build_model as flow_obj
    from anatomorph.tasks.errors import AnatomorphError, InputError
    from anatomorph.tasks.target.ingest.task import check_size, read_scan, scan_input

    _check_until(until)
    scan = str(scan)
    resolved = resolve_params(template, params, STEPS)
    si = scan_input(scan)
    try:
        return _run(flow_obj, {"scan": si, "params": resolved, "until": until}, name or Path(scan).stem,
                    str(Path(scan).resolve()), TARGET_FILES, out=out, cache=cache, orchestrate=orchestrate,
                    preflight=lambda: check_size(si.path, len(read_scan(si)[1]), **resolved.get("ingest", {})),
                    scan_digest=si.digest, kind="run")
    except AnatomorphError as e:  # every one-line error names the file it is about
        if scan in str(e) or si.path in str(e) or (isinstance(e, InputError) and Path(e.path).is_file()):
            raise
        raise AnatomorphError(f"{scan}: {e}") from None


def demo_digest() -> str:
    """The demo head's identity for the run record (its spec's digest)."""
    from anatomorph.tasks.heads.task import DEMO_SPEC_DICT
    from anatomorph.tasks.store import canonical_json, sha256_bytes

    return "demo:" + sha256_bytes(canonical_json(DEMO_SPEC_DICT))


def demo(out: str | Path = "out", *, template: str = "default",
         params: Mapping[str, Mapping[str, Any]] | None = None, until: str | None = None,
         cache: str | Path | None = None, orchestrate: str = "auto") -> Result:
    """The built-in demo head through the whole pipeline, into ``out/demo``
    (``anatomorph demo``); the arguments are those of :func:`build_model`."""
    from anatomorph.flows.build_model import STEPS
    from anatomorph.flows.demo import DEMO_STEPS, demo as flow_obj

    _check_until(until)
    resolved = resolve_params(template, params, STEPS + DEMO_STEPS)
    return _run(flow_obj, {"params": resolved, "until": until}, "demo", "built-in demo head",
                {"demo_head.ply": "demo_head", "truth.json": "truth", **TARGET_FILES},
                out=out, cache=cache, orchestrate=orchestrate, scan_digest=demo_digest(), kind="demo")


def rerun(folder: str | Path, *, template: str = "default", cache: str | Path | None = None,
          orchestrate: str = "auto") -> Result:
    """The run that made ``folder`` (an ``out/<name>`` folder), again, with the person's
    edits of its landmarks.json / curves.json: only what depends on them runs
    (``anatomorph rerun``)."""
    from anatomorph.flows.outdir import RUN_FILE, read_run_record
    from anatomorph.tasks.errors import AnatomorphError

    folder = Path(folder)
    rec = read_run_record(folder)
    if rec is None:
        raise AnatomorphError(f"{folder}: no readable {RUN_FILE}; this is not an output folder made by "
                              "`anatomorph run` (run that first)")
    name = rec.get("name") or folder.name
    if folder.name != name:
        raise AnatomorphError(f"{folder}: {RUN_FILE} belongs to target {name!r}; rerun its own folder")
    # the recorded parameters are the resolved ones: they override the profile's
    params, until = rec.get("params", {}), rec.get("until")
    if rec.get("kind") == "demo":
        return demo(folder.parent, template=template, params=params, until=until, cache=cache,
                    orchestrate=orchestrate)
    scan = rec.get("scan", "")
    if not Path(scan).is_file():
        raise AnatomorphError(f"{folder / RUN_FILE}: the scan it was made from, {scan}, is gone; run "
                              f"`anatomorph run SCAN --out {folder.parent} --name {name}` with the scan")
    return build_model(scan, folder.parent, template=template, params=params, until=until, name=name,
                       cache=cache, orchestrate=orchestrate)


def resolve_target(folder: str | Path, cache: str | Path | None = None):
    """(store, outputs, run record) of the run that made ``folder``, from the cache only
    (nothing is computed; a missing step names the command that completes it)."""
    from anatomorph.flows.outdir import RUN_FILE, find_edits, read_run_record
    from anatomorph.tasks.errors import AnatomorphError
    from anatomorph.tasks.steps import NeedsCompute, resolving

    folder = Path(folder)
    rec = read_run_record(folder)
    if rec is None:
        raise AnatomorphError(f"{folder}: no readable {RUN_FILE}; run `anatomorph run SCAN` first")
    store = _store(cache)
    params = rec.get("params", {})
    edits = find_edits(folder, rec.get("scan_digest", ""))
    if rec.get("kind") == "demo":
        from anatomorph.flows.demo import demo as flow_obj

        kwargs = {"params": params, "edits": edits, "until": rec.get("until")}
    else:
        from anatomorph.flows.build_model import build_model as flow_obj
        from anatomorph.tasks.target.ingest.task import scan_input

        kwargs = {"scan": scan_input(rec["scan"]), "params": params, "edits": edits,
                  "until": rec.get("until")}
    with resolving(store, rec.get("name", folder.name)):
        try:
            outs = flow_obj.fn(**kwargs)
        except NeedsCompute as e:
            raise AnatomorphError(f"{folder}: the model is not complete in the cache (step {e.step}: "
                                  f"{e.why}); run `anatomorph rerun {folder}` first") from None
    return store, outs, rec


def simulate(folder: str | Path, preset: str | None = None, *,
             activations: Mapping[str, float] | str | Path | None = None, jaw_deg: float | None = None,
             cache: str | Path | None = None, contact: bool = False) -> Result:
    """Simulate the model in ``folder`` (an ``out/<name>`` folder of a complete run)
    with a preset (default ``smile``; ``"all"``: every preset and a sheet) or with ``activations``
    (``{muscle: 0..1}``, or a JSON file of them); writes ``folder/simulate/<label>/``
    (``anatomorph simulate``). ``contact``: keep the skin off itself and off the teeth and
    eyeballs (``anatomorph simulate --contact``; :mod:`tasks.simulation.simulate.contact`)."""
    from anatomorph.flows.simulate import export_simulation, simulate_model
    from anatomorph.tasks.simulation.simulate.task import load_activations_file

    folder = Path(folder)
    store, refs, T = _model_refs(folder, cache)
    own = "activations"
    if isinstance(activations, (str, Path)):
        own = Path(activations).stem
        activations = load_activations_file(str(activations))
    elif activations is not None:
        activations = dict(activations)
    preset = preset or ("smile" if activations is None else None)
    label = preset or own
    _say(f"anatomorph: simulate {label} on {folder}")
    t0 = time.perf_counter()
    res = simulate_model(store, refs, preset or None, activations=activations, jaw_deg=jaw_deg,
                         params={"simulate": {"to_target": T, **({"contact": True} if contact else {})}},
                         mode="direct")
    dest = folder / "simulate" / label
    export_simulation(store, res, dest)
    seconds = time.perf_counter() - t0
    rep_path = dest / "report.json"
    report = json.loads(rep_path.read_text()) if rep_path.is_file() else {}
    return Result(name=label, folder=dest, report=report, warnings=list(report.get("warnings", [])),
                  needs_review=False, paths=_published(dest), seconds=round(seconds, 3))


def rig(folder: str | Path, *, jaw_degs: Sequence[float] | None = None,
        targets: Sequence[str] | None = None, jobs: int = 1, cache: str | Path | None = None) -> Result:
    """The blendshape rig of the model in ``folder`` (``anatomorph simulate OUT/<name>
    --rig``): one quasistatic solve per preset, per muscle at full activation (paired
    muscles: both sides, and each side) and per jaw angle (``jaw_degs``, default
    :data:`flows.rig.JAW_DEGS`, inside the joint's range), each a cached ``simulate``
    step; writes ``folder/rig/`` (``rig.glb`` with one morph target each, ``obj/``,
    ``rig.json``, ``preview.png``), in the target's frame and units; ``targets``: only
    these target names (a smaller rig); ``jobs``: solves at once (worker processes).
    ``report``: rig.json
    plus ``solves`` (per target: ran or reused, seconds of this call)."""
    from anatomorph.flows.rig import JAW_DEGS, export_rig, rig_model

    folder = Path(folder)
    store, refs, T = _model_refs(folder, cache)
    _say(f"anatomorph: rig of {folder}")
    t0 = time.perf_counter()
    res = rig_model(store, refs, jaw_degs=JAW_DEGS if jaw_degs is None else tuple(jaw_degs),
                    targets=None if targets is None else list(targets), jobs=int(jobs or 1),
                    params={"simulate": {"to_target": T}}, mode="direct", say=_say)
    dest = folder / "rig"
    export_rig(store, res, dest)
    seconds = time.perf_counter() - t0
    report = dict(store.load_json(res["rig_json"]), solves=res["solves"])
    return Result(name="rig", folder=dest, report=report, warnings=[], needs_review=False,
                  paths=_published(dest), seconds=round(seconds, 3))


def _model_refs(folder: Path, cache):
    """(store, simulation refs, canonical -> target similarity) of a complete run's
    model: the exported flesh (model/flesh.vtu: the remeshed, quality-checked tets) with
    the morphed muscles, skin and joint; no embedding given, so ``template_embed``
    computes the muscle embedding and skin binding of these tets (cached)."""
    from anatomorph.tasks.errors import AnatomorphError

    store, outs, rec = resolve_target(folder, cache)
    if "model_tets" not in outs:
        if rec.get("until"):
            raise AnatomorphError(f"{folder}: the model was built only until {rec.get('until')}; run "
                                  "`anatomorph run SCAN` without --until first")
        raise AnatomorphError(f"{folder}: the run record has no remeshed flesh (model_tets); run "
                              f"`anatomorph rerun {folder}` first")
    refs = {"tets_npz": outs["model_tets"], "muscles": outs["model_muscles"],
            "skin": outs["surface_canonical"], "joint": outs["model_joint"]}
    if "template_skin" in outs:
        refs["cap_skin"] = outs["template_skin"]  # its is_cap field: the neck cap nodes
    if "model_eye_parts" in outs:
        refs["parts"] = outs["model_eye_parts"]  # the exported eyeballs: the lids slide on them
    return store, refs, store.load_json(outs["orientation"])["T_canonical_to_target"]


def batch(folder: str | Path, out: str | Path, *, jobs: int | None = None, cache: str | Path | None = None,
          params: Mapping[str, Mapping[str, Any]] | None = None, until: str | None = None,
          recursive: bool = False, orchestrate: str = "auto", dask: str | None = None,
          emit: Callable[[str], None] | None = None) -> dict:
    """Every mesh in ``folder`` through :func:`build_model` into ``out`` (``anatomorph
    batch``); one failed target never stops the others. Returns the summary written to
    ``out/summary.json`` (``exit_code``: 0 all done, else that of the worst target).
    ``emit``: where the progress lines go (default: stderr)."""
    from anatomorph.flows.batch import run_batch

    _check_until(until)
    return run_batch(folder, out, jobs=jobs, cache=None if cache is None else str(cache), params=params,
                     until=until, recursive=recursive, orchestrate=orchestrate, dask=dask, emit=emit)


def template_outputs(*, template: str = "default", params: Mapping[str, Mapping[str, Any]] | None = None,
                     cache: str | Path | None = None, build: bool = True, orchestrate: str = "auto"):
    """(store, outputs, step events) of the template: built where needed (``build``),
    else read from the cache only (a missing step names ``anatomorph template build``)."""
    from anatomorph.flows.build_template import TEMPLATE_STEPS, build_template as flow_obj
    from anatomorph.flows.runner import run_flow
    from anatomorph.tasks.errors import AnatomorphError
    from anatomorph.tasks.steps import NeedsCompute, resolving

    store = _store(cache)
    resolved = resolve_params(template, params, TEMPLATE_STEPS)
    if build:
        _say(f"anatomorph: template; cache {store.root}")
        fr = run_flow(flow_obj, {"params": resolved}, store=store, slot="template",
                      orchestrate=orchestrate, on_event=_echo_event)
        n_reused = sum(e.status == "reused" for e in fr.events)
        _say(f"anatomorph: template ready in {fr.seconds:.1f} s: {len(fr.events) - n_reused} steps ran, "
             f"{n_reused} reused")
        return store, fr.outputs, fr.events
    with resolving(store, "template") as rc:
        try:
            outs = flow_obj.fn(params=resolved)
        except NeedsCompute as e:
            raise AnatomorphError(f"the template is not built (step {e.step}: {e.why}); "
                                  "run `anatomorph template build`") from None
    return store, outs, rc.events


def build_template(*, template: str = "default", params: Mapping[str, Mapping[str, Any]] | None = None,
                   cache: str | Path | None = None, orchestrate: str = "auto") -> dict:
    """Build (or find in the cache) the template: skin, bones, muscles, flesh tets and
    the Poisson factorizations every target shares. Returns its artifact references
    (``{name: Ref}``; ``str(ref)`` is the digest)."""
    return template_outputs(template=template, params=params, cache=cache, build=True,
                            orchestrate=orchestrate)[1]
