"""``anatomorph serve DIR --out OUT --cron "0 2 * * *"``: the batch as a scheduled Prefect
deployment on this machine.

The ``batch`` flow (:func:`batch_flow`) runs :func:`anatomorph.flows.api.batch` — the same
batch as ``anatomorph batch`` (worker processes or Dask, one ``build-model`` flow run per
target that has something to compute, each with its artifacts) — and attaches the batch
summary table as artifacts of its own flow run. :func:`serve` registers it as deployment
``batch/<name>`` with the cron schedule and keeps a Prefect runner polling for scheduled
runs in the foreground (``flow.serve``) until Ctrl-C or SIGTERM, which pause the schedule.

The Prefect server: the one ``PREFECT_API_URL`` names (``anatomorph dashboard``), else a
full local server (scheduler and UI) started for as long as ``serve`` runs, its SQLite
database under ``$ANATOMORPH_STATE/serve/`` (schedules are only kept while a server runs:
for a schedule that outlives this process use the dashboard).
"""

from __future__ import annotations

import os
import re
import sys
from pathlib import Path
from typing import Any

FLOW_NAME = "batch"


def _emitter():
    """Progress lines to the flow run's log (the dashboard) and to stderr."""
    from prefect import get_run_logger

    logger = get_run_logger()

    def emit(line: str) -> None:
        logger.info(line)
        print(line, file=sys.stderr, flush=True)

    return emit


def _batch_flow(dir: str, out: str, jobs: int | None = None, cache: str | None = None,
               sets: list[str] | None = None, recursive: bool = False, dask: str | None = None) -> Any:
    """Every scan in ``dir`` as one target run (``anatomorph batch``); the flow run fails
    when some target failed (its message says how many), the summary is its artifact."""
    from prefect.settings import PREFECT_API_URL
    from prefect.states import Completed, Failed

    from anatomorph.flows import api
    from anatomorph.flows.batch import format_table

    url = PREFECT_API_URL.value()
    if url:  # the targets' flow runs go to the same server as this one
        os.environ["PREFECT_API_URL"] = url
    summary = api.batch(dir, out, jobs=jobs, cache=cache, params=api.parse_set(sets or []),
                        recursive=recursive, emit=_emitter(), dask=dask)
    print(format_table(summary["targets"]), end="", file=sys.stderr)
    publish_batch_artifacts(summary)
    c = summary["counts"]
    msg = f"{c['done']} of {c['total']} targets done, {c['failed']} failed (exit code {summary['exit_code']})"
    if summary["exit_code"] != 0:
        return Failed(message=msg, data=summary)
    return Completed(message=msg, data=summary)


# The flow object is made on first use (PEP 562), so that building the command line does
# not import Prefect before flows._runtime.configure() has set its environment; Prefect's
# runner loads the deployment's entrypoint ``flows.serve.batch_flow`` the same way.
_batch_flow.__name__ = _batch_flow.__qualname__ = "batch_flow"
_FLOW = None


def __getattr__(name: str):
    global _FLOW
    if name == "batch_flow":
        if _FLOW is None:
            from prefect import flow

            _FLOW = flow(_batch_flow, name=FLOW_NAME, log_prints=False, validate_parameters=False)
        return _FLOW
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def publish_batch_artifacts(summary: dict) -> None:
    """A table artifact (one row per target) and a markdown summary on the current flow run."""
    from prefect.artifacts import create_markdown_artifact, create_table_artifact

    from anatomorph.flows.batch import _COLUMNS, _summary_rows
    from anatomorph.flows.dashboard import artifact_key

    rows = [dict(zip(_COLUMNS, r)) for r in _summary_rows(summary["targets"])]
    key = artifact_key(Path(summary["dir"]).name or "batch", "batch")
    create_table_artifact(rows, key=key, description=f"anatomorph batch over {summary['dir']}")
    c = summary["counts"]
    md = [f"# anatomorph batch: {summary['dir']}", "",
          f"{c['done']} of {c['total']} done, {c['failed']} failed, {summary['seconds']:.1f} s, "
          f"exit code {summary['exit_code']}; outputs in `{summary['out']}` (index.html, summary.json)", "",
          "| " + " | ".join(_COLUMNS) + " |", "|" + "---|" * len(_COLUMNS)]
    md += ["| " + " | ".join(str(v).replace("|", "/") for v in r.values()) + " |" for r in rows]
    create_markdown_artifact("\n".join(md) + "\n", key=key + "-summary",
                             description="the batch summary table")


def deployment_name(folder: str | Path) -> str:
    base = re.sub(r"[^A-Za-z0-9._-]+", "-", Path(folder).resolve().name).strip("-.") or "scans"
    return f"nightly-{base}"


def _check_cron(cron: str, timezone: str) -> None:
    from prefect.client.schemas.schedules import CronSchedule

    from anatomorph.tasks.errors import AnatomorphError

    try:
        CronSchedule(cron=cron, timezone=timezone)
    except ValueError as e:  # pydantic's ValidationError is one
        what = "time zone" if "timezone" in str(e).lower() else "cron expression"
        raise AnatomorphError(f"--cron {cron!r} --timezone {timezone!r}: not a valid {what} "
                              "(e.g. --cron \"0 2 * * *\": every day at 02:00)") from None


def serve(folder: str, out: str, *, cron: str, timezone: str = "UTC", name: str | None = None,
          jobs: int | None = None, cache: str | None = None, sets: list[str] | None = None,
          recursive: bool = False, dask: str | None = None) -> int:
    """Register the deployment and serve it in the foreground (see the module docstring)."""
    from prefect.schedules import Cron
    from prefect.settings import PREFECT_API_URL, temporary_settings
    from prefect.types.entrypoint import EntrypointType

    from anatomorph.flows._runtime import LocalServer, state_dir
    from anatomorph.tasks.errors import AnatomorphError

    _check_cron(cron, timezone)
    import signal

    signal.signal(signal.SIGINT, signal.default_int_handler)  # Ctrl-C stops, even if started ignored
    folder_p = Path(folder).expanduser().resolve()
    if not folder_p.is_dir():
        raise AnatomorphError(f"{folder}: {'not a folder' if folder_p.exists() else 'no such folder'}")
    name = name or deployment_name(folder_p)
    params = {"dir": str(folder_p), "out": str(Path(out).expanduser().resolve()), "jobs": jobs,
              "cache": str(Path(cache).expanduser().resolve()) if cache else None, "sets": list(sets or []),
              "recursive": recursive, "dask": dask}
    url = os.environ.get("PREFECT_API_URL", "")
    server = None
    if not url:
        print("anatomorph: no PREFECT_API_URL (no dashboard): starting a local Prefect server for the schedule",
              file=sys.stderr, flush=True)
        server = LocalServer(ui=True, database=state_dir() / "serve" / "prefect.db", log_name="serve-server.log")
        url = server.start()
        os.environ["PREFECT_API_URL"] = url
        print(f"anatomorph: its UI: {server.ui_url}", file=sys.stderr, flush=True)
    print(f"anatomorph: serving deployment '{FLOW_NAME}/{name}' on {url}: {folder_p} -> {params['out']}, "
          f"cron {cron!r} ({timezone}); Ctrl-C stops (and pauses the schedule)", file=sys.stderr, flush=True)
    try:
        with temporary_settings(updates={PREFECT_API_URL: url}):
            __getattr__("batch_flow").serve(name=name, schedules=[Cron(cron, timezone=timezone)], parameters=params,
                             description=f"anatomorph batch over {folder_p}", tags=["anatomorph"],
                             pause_on_shutdown=True, print_starting_message=False,
                             entrypoint_type=EntrypointType.MODULE_PATH)
    finally:
        if server is not None:
            server.stop()
    print("anatomorph: serve stopped", file=sys.stderr, flush=True)
    return 0


def cmd_serve(args) -> int:
    if args.jobs is not None and args.jobs < 1:
        raise SystemExit("anatomorph: error: --jobs must be at least 1")
    return serve(args.dir, args.out, cron=args.cron, timezone=args.timezone, name=args.name, jobs=args.jobs,
                 cache=args.cache, sets=args.set, recursive=args.recursive, dask=args.dask)


def add_parser(sub, parents) -> None:
    """The ``serve`` sub-command (called from :func:`flows.cli.build_parser`)."""
    s = sub.add_parser("serve", parents=parents, help="run the batch on a schedule (a Prefect deployment)",
                       description="Serve `anatomorph batch DIR --out OUT` as the scheduled Prefect "
                                   "deployment batch/NAME on this machine, in the foreground until Ctrl-C "
                                   "(which pauses the schedule). Runs report to the server PREFECT_API_URL "
                                   "names (see `anatomorph dashboard`); without one a local server is "
                                   "started for as long as this runs.")
    s.add_argument("dir", metavar="DIR", help="folder of head meshes")
    s.add_argument("--cron", required=True, help='when to run, a cron expression, e.g. "0 2 * * *" (02:00 daily)')
    s.add_argument("--timezone", default="UTC", help="time zone of --cron (default UTC), e.g. Europe/Paris")
    s.add_argument("--name", default=None, help="deployment name (default: nightly-<DIR name>)")
    s.add_argument("--jobs", "-j", type=int, default=None, metavar="N", help="as for `anatomorph batch`")
    s.add_argument("--recursive", "-r", action="store_true", help="also look in sub-folders")
    s.add_argument("--dask", metavar="ADDRESS", default=None, help="as for `anatomorph batch`")
    s.set_defaults(func=cmd_serve)
