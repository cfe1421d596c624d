"""The ``anatomorph`` command line."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import traceback
from pathlib import Path

from anatomorph.flows import _runtime, api
from anatomorph.tasks.errors import AnatomorphError

EXIT_OK, EXIT_FAIL, EXIT_INPUT = 0, 1, 2


def _api_params(args) -> dict:
    try:
        return api.parse_set(getattr(args, "set", []))
    except AnatomorphError as e:
        raise SystemExit(f"anatomorph: error: {e}") from None


def _print_outputs(res) -> int:
    print(f"outputs: {res.folder}")
    print(f"report:  {res.folder / 'report.html'}")
    return EXIT_OK


def cmd_run(args) -> int:
    return _print_outputs(api.build_model(args.scan, args.out, template=args.template, params=_api_params(args),
                                          until=args.until, name=args.name, cache=args.cache,
                                          orchestrate=args.orchestrate))


def cmd_demo(args) -> int:
    return _print_outputs(api.demo(args.out, template=args.template, params=_api_params(args),
                                   until=args.until, cache=args.cache, orchestrate=args.orchestrate))


def cmd_rerun(args) -> int:
    """``anatomorph rerun OUT/<name>``: see :func:`anatomorph.flows.api.rerun`."""
    return _print_outputs(api.rerun(args.folder, template=args.template, cache=args.cache,
                                    orchestrate=args.orchestrate))


def cmd_simulate(args) -> int:
    """``anatomorph simulate OUT/<name> --preset P | --activations FILE [--jaw DEG] | --rig``."""
    if args.rig:
        if args.preset or args.activations or args.jaw is not None:
            raise AnatomorphError("--rig makes every preset, muscle and jaw target; it takes no "
                                  "--preset, --activations or --jaw")
        res = api.rig(args.folder, jobs=args.jobs, cache=args.cache)
        r = res.report
        print(f"anatomorph: rig of {r['n_targets']} morph targets ({r['n_solves']} solves) in "
              f"{res.seconds:.1f} s; rig.glb {r['glb_bytes'] / 1e6:.1f} MB")
        print(f"outputs: {res.folder}")
        return EXIT_OK
    res = api.simulate(args.folder, args.preset or None, activations=args.activations, jaw_deg=args.jaw,
                       cache=args.cache, contact=args.contact)
    print(f"anatomorph: simulated in {res.seconds:.1f} s")
    print(f"outputs: {res.folder}")
    return EXIT_OK


def cmd_batch(args) -> int:
    """``anatomorph batch DIR``: see :mod:`anatomorph.flows.batch`."""
    from anatomorph.flows.batch import format_table

    if args.jobs is not None and args.jobs < 1:
        raise SystemExit("anatomorph: error: --jobs must be at least 1")
    if getattr(args, "template", "default") != "default":
        os.environ["ANATOMORPH_TEMPLATE"] = args.template  # the workers read it
    summary = api.batch(args.dir, args.out, jobs=args.jobs, cache=args.cache, params=_api_params(args),
                        until=args.until, recursive=args.recursive, orchestrate=args.orchestrate,
                        dask=args.dask)
    out = Path(args.out)
    print(format_table(summary["targets"]), end="")
    print(f"index:   {out / 'index.html'}")
    print(f"summary: {out / 'summary.json'}")
    return summary["exit_code"]


def _template_outputs(args, *, build: bool):
    return api.template_outputs(template=args.template, params=_api_params(args), cache=args.cache,
                                build=build, orchestrate=getattr(args, "orchestrate", "auto"))


def template_summary(store, outs: dict, events) -> dict:
    """What `anatomorph template info` prints: counts, symmetry, bone-to-skin depths,
    digests, build times."""
    skin = store.load_json(outs["skin_report"])
    bones = store.load_json(outs["bones_report"])
    rec = {e.step: store.read_record(e.key) for e in events}
    return {
        "skin": skin["skin"],
        "parts": skin["parts"],
        "bones": bones,
        "muscles": store.load_json(outs["muscles_report"]),
        "tets": store.load_json(outs["tets_report"]),
        "digests": {k: str(v) for k, v in outs.items()},
        "build_seconds": {k: (r or {}).get("seconds") for k, r in rec.items()},
    }


def cmd_template_build(args) -> int:
    store, outs, events = _template_outputs(args, build=True)
    print(json.dumps({k: str(v) for k, v in outs.items()}, indent=2))
    return EXIT_OK


def _short_lists(v, n: int = 8):
    """``v`` with every list of more than ``n`` numbers replaced by its count, median and
    range (the text view of ``template info``; ``--json`` keeps the lists)."""
    if isinstance(v, dict):
        return {k: _short_lists(x, n) for k, x in v.items()}
    if isinstance(v, list) and len(v) > n and all(isinstance(x, (int, float)) for x in v):
        a = sorted(v)
        return {"count": len(a), "median": a[len(a) // 2], "min": a[0], "max": a[-1]}
    if isinstance(v, list):
        return [_short_lists(x, n) for x in v]
    return v


def cmd_template_info(args) -> int:
    store, outs, events = _template_outputs(args, build=False)
    info = template_summary(store, outs, events)
    if args.json:
        print(json.dumps(info, indent=2))
        return EXIT_OK
    sk = info["skin"]
    print(f"skin      {sk['vertices']} vertices, {sk['triangles']} triangles, symmetry error "
          f"{sk['symmetry_error']:.2e} m, boundary loops after cap {sk['boundary_loops_after_cap']}")
    for name, p in info["parts"].items():
        print(f"  {name:<12} {p['vertices']:>6} vertices {p['triangles']:>6} triangles, "
              f"symmetry error {p['symmetry_error']:.2e} m")
    b = info["bones"]
    for k, v in b.items():
        if k != "landmarks":
            print(f"bones     {k}: {json.dumps(_short_lists(v))}")
    if "landmarks" in b:
        print("tissue depth at the craniofacial landmarks (mm): target / achieved (measured to)")
        for row in b["landmarks"]:
            print(f"  {row['name']:<24} {row['target_mm']:6.1f} / {row['achieved_mm']:6.1f}"
                  f"  ({row.get('measured_to', 'bone')})")
    m = info["muscles"]
    print(f"muscles   {m['count']}, symmetry error {m['symmetry_error_m']:.2e} m, smallest fraction "
          f"of samples inside the flesh {m['min_inside_samples']:.3f}: {', '.join(m['names'])}")
    q = info["tets"]["quality"]
    print(f"flesh     {info['tets']['counts']}, inverted {q['n_inverted']}, dihedral angles (deg) "
          f"{json.dumps(q['min_dihedral_deg'])}; asymmetry {json.dumps(info['tets']['asymmetry'])}")
    print("digests:")
    for k, v in info["digests"].items():
        print(f"  {k:<14} {v}")
    print("build seconds: " + ", ".join(f"{k} {v}" for k, v in info["build_seconds"].items()))
    return EXIT_OK


def cmd_template_preview(args) -> int:
    """``anatomorph template preview``: three PNGs of the built template in ``--out``:
    skin.png (front and side, landmarks and curves), anatomy.png (cranium, jaw, eyes,
    teeth, tongue and muscles inside a cut-away skin), muscles.png (muscles on the skull)."""
    import numpy as np

    from anatomorph.tasks.previews.curves import render_curves_png
    from anatomorph.tasks.previews.model import anatomy_layers, anatomy_png
    from anatomorph.tasks.template.embed.core import muscles_from_json
    from anatomorph.tasks.previews.template_muscles import render_png

    store, outs, _ = _template_outputs(args, build=False)
    out = Path(args.out).expanduser()
    out.mkdir(parents=True, exist_ok=True)

    def write(name: str, data: bytes) -> Path:  # atomic: a reader never sees half a PNG
        p = out / name
        tmp = out / f".{name}.{os.getpid()}.tmp"
        tmp.write_bytes(data)
        os.replace(tmp, p)
        print(p)
        return p

    SV, SF, _ = store.load_mesh(outs["skin"])
    lms = {k: np.asarray(v["position"], np.float64)
           for k, v in store.load_json(outs["landmarks"])["landmarks"].items()}
    curves = {k: np.asarray(v["canonical"] if isinstance(v, dict) else v, np.float64)
              for k, v in store.load_json(outs["curves"])["curves"].items()}
    write("skin.png", render_curves_png(SV, SF, curves, lms, order=list(curves)))

    layers = anatomy_layers(store, skin=outs["skin"], cranium=outs["cranium"], jaw=outs["jaw"],
                            parts=outs["parts"], muscles=outs["muscles"],
                            muscle_surfaces=outs["muscle_surfaces"], tongue=outs.get("tongue"))
    write("anatomy.png", anatomy_png(layers, title=f"anatomorph template ({args.template})"))

    cranium, jaw = store.load_mesh(outs["cranium"])[:2], store.load_mesh(outs["jaw"])[:2]
    write("muscles.png", render_png(muscles_from_json(store.load_json(outs["muscles"])), cranium, jaw))
    return EXIT_OK


def _parent_parsers():
    """(common, target, target_orch): the options shared by the sub-commands."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--cache", metavar="DIR", default=None,
                        help="artifact cache folder (default: $ANATOMORPH_CACHE, else cache/ of the "
                             "source checkout, else ~/.cache/anatomorph); several processes or machines "
                             "may share one")
    common.add_argument("--wheels", metavar="DIR", default=None,
                        help="folder holding the pinned source wheels (anny, myo-sim, mediapipe) for "
                             "offline use; the same as ANATOMORPH_WHEELS (their sha256 is checked either way)")
    common.add_argument("-v", "--verbose", action="store_true", help="also show Prefect's own log")
    common.add_argument("--template", metavar="NAME", default=os.environ.get("ANATOMORPH_TEMPLATE", "default"),
                        help="template settings: default, or coarse (quick, for tests); the same as "
                             "ANATOMORPH_TEMPLATE")
    target = argparse.ArgumentParser(add_help=False)
    target.add_argument("--out", metavar="DIR", default="out",
                        help="output folder; results go to DIR/<name>/ (default: ./out)")
    target.add_argument("--set", metavar="STEP.PARAM=VALUE", action="append", default=[],
                        help="override a step parameter, e.g. --set clean.min_component_area_frac=0.02 "
                             "(repeatable; VALUE is JSON or a plain string)")
    target.add_argument("--until", metavar="STAGE", default=None,
                        choices=("landmarks", "curves", "surface_morph", "volume_morph", "export_model"),
                        help="stop after this stage: landmarks (analysis only, no template needed), "
                             "curves, surface_morph, volume_morph, or export_model (the default: all)")
    target.add_argument("--step-timeout", metavar="SECONDS", type=float, default=None,
                        help="fail a step that computes for longer than this (default: "
                             "$ANATOMORPH_STEP_TIMEOUT, else 1800; 0: no limit); in a batch only that "
                             "target fails")
    target.add_argument("--max-memory", metavar="GB", type=float, default=None,
                        help="address-space limit of the run (of each batch worker): a step needing "
                             "more fails with one line instead of exhausting the machine (default: "
                             "$ANATOMORPH_MAX_MEMORY, else none)")
    target_orch = argparse.ArgumentParser(add_help=False)
    target_orch.add_argument("--orchestrate", choices=("auto", "always"), default="auto",
                             help="auto: skip Prefect when every step is already cached and no Prefect "
                                  "server is configured; always: run every step as a Prefect task")

    return common, target, target_orch


def build_parser() -> argparse.ArgumentParser:
    common, target, target_orch = _parent_parsers()
    p = argparse.ArgumentParser(
        prog="anatomorph",
        description="Build a simulatable anatomical face model from one head surface mesh.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    r = sub.add_parser("run", parents=[common, target, target_orch], help="build the model of one scan",
                       description="Build the model of one head mesh (OBJ, PLY, STL, OFF or GLB; any "
                                   "pose, units and resolution). Steps already in the cache are reused.")
    r.add_argument("scan", metavar="SCAN", help="the head mesh file")
    r.add_argument("--name", default=None, help="output name (default: the file name without extension)")
    r.set_defaults(func=cmd_run)
    d = sub.add_parser("demo", parents=[common, target, target_orch], help="run on the built-in demo head",
                       description="Build the built-in demo head (a MakeHuman HM08 variant made from the "
                                   "pinned CC0 sources) and run the whole pipeline on it.")
    d.set_defaults(func=cmd_demo)
    _add_batch(sub, common, target, target_orch)
    from anatomorph.flows import dashboard, serve  # `anatomorph dashboard`, `anatomorph serve`

    dashboard.add_parser(sub, [common])
    serve.add_parser(sub, [common, target])
    rr = sub.add_parser(
        "rerun", parents=[common, target_orch], help="run a target again after editing its landmarks/curves",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Run the target that made OUT/<name>/ again (the same scan and --set values,\n"
                    "from OUT/<name>/run.json), using the person's edits of landmarks.json and\n"
                    "curves.json in that folder: the steps before the edited result are reused,\n"
                    "the ones after it run again. An edit stays in force on later runs; delete\n"
                    "the file to get the detected result back. A bad edit fails with one line\n"
                    "naming the landmark or curve and point, and the folder is left as it was.")
    rr.add_argument("folder", metavar="OUT/NAME", help="a target's output folder")
    rr.set_defaults(func=cmd_rerun)
    _add_simulate(sub, common)
    _add_template(sub, common, target_orch)
    return p


def _add_batch(sub, common, target, target_orch) -> None:
    b = sub.add_parser(
        "batch", parents=[common, target, target_orch], help="build the model of every scan in a folder",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Run every supported mesh (OBJ, PLY, STL, OFF, GLB) in DIR as one target, in\n"
                    "parallel worker processes; each target does what `anatomorph run SCAN` does,\n"
                    "its outputs in OUT/<name>/ (name: the file name without extension, made safe;\n"
                    "scans sharing a name get their extension appended). Hidden files (.*) and\n"
                    "partial ones (*.part, *.tmp) are skipped. Steps already in the cache are\n"
                    "reused, so a re-run only computes new or edited scans. One temporary Prefect\n"
                    "server serves the whole batch (none if PREFECT_API_URL is set, or if nothing\n"
                    "needs computing); one line per target as it starts and ends, then a summary.",
        epilog="outputs:\n"
               "  OUT/<name>/            each target's files and report (as `anatomorph run`)\n"
               "  OUT/<name>.error.log   a failed target's log (and traceback, for an internal error)\n"
               "  OUT/summary.json       every target: status, seconds, steps ran/reused, quality\n"
               "  OUT/index.html         the same table, linking each target's report.html\n"
               "\nexit codes:\n"
               "  0  every target succeeded\n"
               "  3  some targets failed (the others are done)\n"
               "  4  every target failed\n"
               "  2  nothing was run: bad DIR, no mesh files in it, or a bad option\n"
               "  1  internal error of the batch itself; 130 interrupted")
    b.add_argument("dir", metavar="DIR", help="folder of head meshes")
    b.add_argument("--jobs", "-j", type=int, default=None, metavar="N",
                   help="targets run at the same time, each in its own process (default: the "
                        "number of CPUs, at most the number of targets)")
    b.add_argument("--recursive", "-r", action="store_true", help="also look in sub-folders")
    b.add_argument("--dask", metavar="ADDRESS", default=None,
                   help="run the targets on the Dask cluster at ADDRESS (e.g. tcp://host:8786), or "
                        "'local' for a local cluster of --jobs worker processes; the cache and OUT must "
                        "be on a file system every worker shares")
    b.set_defaults(func=cmd_batch)


def _add_simulate(sub, common) -> None:
    sm = sub.add_parser(
        "simulate", parents=[common], help="make an expression on a built model",
        description="Drive a built model (OUT/<name>/, from `anatomorph run`) with muscle activations: "
                    "a named preset from templates/presets/ (neutral, eyes_open, eyes_closed, smile, "
                    "brow_raise, frown, pucker, jaw_open; 'all' makes every preset and a sheet), or an "
                    "activation file; results in OUT/<name>/simulate/<preset>/ (skin.ply in template vertex "
                    "order, tets.vtu, report.json, preview.png), in the scan's frame and units.")
    sm.add_argument("folder", metavar="OUT/NAME", help="a target's output folder")
    sm.add_argument("--preset", default="", help="a preset name, or 'all' (default: smile, unless --activations)")
    sm.add_argument("--activations", metavar="FILE", default=None,
                    help="JSON {muscle name: activation in [0, 1]} (or {\"activations\": {...}, \"jaw_deg\": x})")
    sm.add_argument("--jaw", metavar="DEG", type=float, default=None, help="jaw rotation in degrees (opening > 0)")
    sm.add_argument("--contact", action="store_true",
                    help="keep the skin from passing through itself (lips, lids) and through the teeth and "
                         "eyeballs (a contact barrier in the solve; several times slower)")
    sm.add_argument("--rig", action="store_true",
                    help="a blendshape rig instead: every preset, every muscle at full activation (paired "
                         "muscles: both sides, _left, _right) and the jaw at 5, 10, 20 degrees, one solve "
                         "each (cached), as OUT/<name>/rig/rig.glb (glTF morph targets), rig/obj/*.obj, "
                         "rig/rig.json, rig/preview.png")
    sm.add_argument("--jobs", "-j", type=int, default=1, metavar="N",
                    help="with --rig: solves run at once in worker processes (default 1; at most the cores)")
    sm.set_defaults(func=cmd_simulate)


def _add_template(sub, common, target_orch) -> None:
    t = sub.add_parser("template", help="build or describe the default anatomical template",
                       description="The default anatomical template, built once from the pinned sources "
                                   "and cached; every target run refers to it by digest.")
    tsub = t.add_subparsers(dest="template_command", metavar="ACTION", required=True)
    orch = argparse.ArgumentParser(add_help=False)
    orch.add_argument("--set", metavar="STEP.PARAM=VALUE", action="append", default=[],
                      help="override a template step parameter (repeatable)")
    tb = tsub.add_parser("build", parents=[common, orch, target_orch], help="build (or reuse) the template")
    tb.set_defaults(func=cmd_template_build)
    ti = tsub.add_parser("info", parents=[common, orch], help="counts, symmetry, tissue depths, digests")
    ti.add_argument("--json", action="store_true", help="print JSON")
    ti.set_defaults(func=cmd_template_info)
    tp = tsub.add_parser("preview", parents=[common, orch],
                         help="write preview PNGs: skin with landmarks and curves, anatomy, muscles")
    tp.add_argument("--out", metavar="DIR", default="template_preview",
                    help="folder for skin.png, anatomy.png and muscles.png (default: ./template_preview)")
    tp.set_defaults(func=cmd_template_preview)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not getattr(args, "command", None):
        build_parser().print_help()
        return EXIT_FAIL
    _runtime.configure(verbose=args.verbose)
    if args.wheels:
        os.environ["ANATOMORPH_WHEELS"] = str(Path(args.wheels).expanduser().resolve())
    _runtime.setup_logging()

    from anatomorph.tasks import limits as _limits
    from anatomorph.tasks.errors import AnatomorphError

    saved_env = {k: os.environ.get(k) for k in (_limits.ENV_TIMEOUT, _limits.ENV_MEMORY)}
    saved_rlimit = None
    try:
        if getattr(args, "step_timeout", None) is not None:
            os.environ[_limits.ENV_TIMEOUT] = repr(max(0.0, args.step_timeout))
        if getattr(args, "max_memory", None) is not None:
            os.environ[_limits.ENV_MEMORY] = repr(args.max_memory)
        _limits.step_timeout(), _limits.memory_limit_gb()  # a bad value: one line, now
        if args.func is not cmd_batch and _limits.memory_limit_gb() is not None:
            import resource

            saved_rlimit = resource.getrlimit(resource.RLIMIT_AS)
            _limits.apply_memory_limit()  # batch: each worker applies it
        return args.func(args)
    except AnatomorphError as e:
        print(f"anatomorph: error: {e}", file=sys.stderr)
        return EXIT_INPUT
    except MemoryError:
        print(f"anatomorph: error: {_limits.memory_message()}", file=sys.stderr)
        return EXIT_INPUT
    except OSError as e:
        msg = _limits.environment_error(e)
        if msg is None:
            return _internal_error(args, e)
        print(f"anatomorph: error: {msg}", file=sys.stderr)
        return EXIT_INPUT
    except KeyboardInterrupt:
        print("anatomorph: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # a bug: one line on the terminal, the traceback in a file
        return _internal_error(args, e)
    finally:
        for k, v in saved_env.items():  # in-process callers (tests) get their environment back
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        if saved_rlimit is not None:
            import resource

            resource.setrlimit(resource.RLIMIT_AS, saved_rlimit)


def _internal_error(args, e: BaseException) -> int:
    logf = _runtime.state_dir() / "last-error.log"
    logf.parent.mkdir(parents=True, exist_ok=True)
    logf.write_text(f"{time.ctime()}\n{traceback.format_exc()}")
    print(f"anatomorph: internal error: {type(e).__name__}: {e} (traceback in {logf})", file=sys.stderr)
    if args.verbose:
        traceback.print_exc()
    return EXIT_FAIL


if __name__ == "__main__":
    sys.exit(main())
