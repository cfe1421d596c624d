"""``anatomorph batch``: every scan in a folder becomes one target run, in parallel.

Wiring only. Each target runs in a worker process through exactly the code path of
``anatomorph run`` (:func:`flows.cli.cmd_run`: resolve from the cache first, else a
Prefect flow run ``build-model`` of its own), its terminal output captured. The parent:

1. finds the scans (:func:`discover`) and gives each a unique, safe output name
   (:func:`target_names`);
2. asks the cache, without Prefect, which targets have something to compute
   (:func:`needs_compute`); only if one does — and ``PREFECT_API_URL`` is not set — it
   starts ONE temporary Prefect API server (:class:`flows._runtime.LocalServer`) for the
   whole batch and hands its URL to the workers that need it, so no worker pays ~10 s for
   a server of its own. With ``PREFECT_API_URL`` set (a dashboard) every target is a flow
   run on that server, cached or not;
3. prints one line when a target starts and when it ends, and an overall line with an
   ETA; then a summary table, also written as ``OUT/index.html`` and ``OUT/summary.json``.

With ``dask`` (``--dask ADDRESS`` or ``--dask local``) the targets go to a Dask cluster
instead (:func:`_execute_dask`): one task per target through ``distributed.Client``, one
target at a time per worker process, the cache and OUT given to the workers as absolute
paths (they must be on a file system all workers share), start notices through Dask's
event topics. ``local`` starts a ``LocalCluster`` of ``jobs`` single-threaded worker
processes for the batch.

A failed target (bad file, or a bug) is reported with a one-line reason; its captured log
(and the traceback, for an unexpected exception) goes to ``OUT/<name>.error.log``, never
to the terminal, and nothing is written to ``OUT/<name>/``. The others go on.
"""

from __future__ import annotations

import html
import io
import json
import os
import signal
import sys
import threading
import time
import traceback
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import redirect_stderr, redirect_stdout
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence
from urllib.parse import quote

#: exit codes of ``anatomorph batch``
EXIT_ALL_OK, EXIT_SOME_FAILED, EXIT_ALL_FAILED = 0, 3, 4

#: a landmark below this confidence counts as "low confidence" (as tasks/target/landmarks logs it)
LOW_LANDMARK_CONFIDENCE = 0.3

#: file names in OUT that belong to the batch itself (a target may not take them)
_RESERVED = ("index.html", "summary.json")
_PARTIAL_SUFFIXES = (".part", ".tmp", ".partial", ".crdownload")
#: how often a target may take its worker process down before it is marked failed
_MAX_ATTEMPTS = 2


# -- finding the targets ---------------------------------------------------------------

def _skipped(name: str) -> bool:
    return name.startswith(".") or name.lower().endswith(_PARTIAL_SUFFIXES) or name.endswith("~")


def discover(folder: str | Path, *, recursive: bool = False,
             exclude: Iterable[str | Path] = ()) -> list[Path]:
    """The supported mesh files in ``folder`` (``tasks.target.ingest.core.SUPPORTED``), sorted by
    name (by relative path with ``recursive``). Hidden files and folders (``.*``), partial
    downloads (``*.part``, ``*.tmp``, ...), symlinked folders and anything under ``exclude``
    (e.g. the output folder and the cache when they lie inside ``folder``) are skipped."""
    from anatomorph.tasks.target.ingest.core import SUPPORTED

    root = Path(folder)
    excl = {Path(e).expanduser().resolve() for e in exclude}
    found: list[Path] = []

    def walk(d: Path) -> None:
        for p in sorted(d.iterdir(), key=lambda q: q.name):
            if _skipped(p.name):
                continue
            if p.is_dir():
                if recursive and not p.is_symlink() and p.resolve() not in excl:  # no loops
                    walk(p)
            elif p.is_file() and p.suffix.lower() in SUPPORTED:
                found.append(p)

    walk(root)
    return sorted(found, key=lambda p: p.relative_to(root).parts)


def _reserved(name: str) -> bool:
    low = name.lower()
    return low in _RESERVED or low.endswith(".error.log")


def target_names(paths: Sequence[Path]) -> list[str]:
    """One output name per scan: ``safe_name(stem)``; when two scans share it, the
    extension is appended (``head_ply``, ``head_obj``), and if that still collides (or
    names a batch file such as ``index.html``) a counter (``_2``, ``_3``, ...) in input
    order. Deterministic; case-insensitive (so it is also safe on macOS file systems);
    every name passes :func:`tasks.target.export.publish.safe_name` unchanged, so none can leave
    OUT."""
    from collections import Counter

    from anatomorph.tasks.target.export.publish import safe_name

    base = [safe_name(p.stem) for p in paths]
    count = Counter(b.lower() for b in base)
    first = [b if count[b.lower()] == 1 else safe_name(f"{b[:110]}_{p.suffix[1:].lower()}")
             for p, b in zip(paths, base)]
    taken: set[str] = set()
    out = []
    for n in first:
        cand, k = n, 1
        while cand.lower() in taken or _reserved(cand):
            k += 1
            cand = safe_name(f"{n[:110]}_{k}")
        taken.add(cand.lower())
        assert safe_name(cand) == cand
        out.append(cand)
    return out


@dataclass
class Target:
    index: int  # 1-based, in sorted order
    name: str  # output folder name, OUT/<name>/
    path: str  # the scan file as given
    needs_compute: bool = True
    api_url: str = ""  # Prefect API the worker reports to ("" = answer from the cache)
    attempts: int = 0


def needs_compute(path: str, name: str, store, params: dict, until: str | None = None,
                  out: str | Path | None = None) -> bool:
    """Whether any step of this target is missing from the cache (a cache-only replay of
    the flow, no Prefect). A bad file counts as nothing to compute: it fails at once."""
    from anatomorph.flows.build_model import build_model
    from anatomorph.tasks.steps import NeedsCompute, resolving
    from anatomorph.tasks.errors import InputError
    from anatomorph.tasks.target.ingest.task import read_scan, scan_input

    try:
        scan = scan_input(path)
    except InputError:
        return False
    from anatomorph.flows.outdir import find_edits

    edits = find_edits(Path(out) / name, scan.digest) if out is not None else {}
    try:
        with resolving(store, name) as rc:
            build_model.fn(scan=scan, params=params, edits=edits, until=until)
    except NeedsCompute:
        if not rc.events:  # a new file: if it is unreadable it fails at once, no Prefect needed
            try:
                read_scan(scan)
            except InputError:
                return False
        return True
    except Exception:  # corrupt cache entries and the like: let the run sort it out
        return True
    return False


# -- the worker ------------------------------------------------------------------------

_QUEUE = None  # start notices to the parent (set in each worker process)


def _worker_init(queue, log_path: str) -> None:
    """Runs once in every worker process."""
    global _QUEUE
    _QUEUE = queue
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C
    # Output from C libraries (fd 1/2) must not reach the terminal either.
    try:
        fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os.close(fd)
    except OSError:
        pass
    from anatomorph.flows import _runtime
    from anatomorph.tasks import limits as _limits

    _runtime.setup_logging()
    try:
        _limits.apply_memory_limit()  # --max-memory: per worker
    except Exception:  # a bad value was refused by the parent already
        pass


def _one_line(s: str) -> str:
    return " ".join(str(s).split())


def run_target(job: dict) -> dict:
    """Run one target the way ``anatomorph run SCAN --name NAME`` does and describe the
    outcome (see :func:`_result`). Never raises for a failed target."""
    from anatomorph.flows import api
    from anatomorph.tasks.errors import AnatomorphError

    if _QUEUE is not None:
        _QUEUE.put(("start", job["index"], time.time()))
    if job.get("api_url"):
        os.environ["PREFECT_API_URL"] = job["api_url"]
    else:
        os.environ.pop("PREFECT_API_URL", None)
    out = Path(job["out"])
    errlog = out / f"{job['name']}.error.log"
    buf = io.StringIO()
    t0 = time.perf_counter()
    reason = tb = ""
    from anatomorph.tasks import limits as _limits

    def last_words(msg: str) -> None:  # the step-time watchdog is about to end this process
        from anatomorph.tasks.store import atomic_write_bytes

        try:
            atomic_write_bytes(errlog, (f"{time.ctime()}\ntarget {job['name']} ({job['path']}) failed: "
                                        f"{msg}\n\n--- log ---\n{buf.getvalue()}").encode())
        finally:
            if _QUEUE is not None and hasattr(_QUEUE, "join_thread"):
                _QUEUE.put(("fatal", job["index"], msg))
                _QUEUE.close()
                _QUEUE.join_thread()  # flushed before os._exit

    _limits.on_hard_exit = last_words
    try:
        with redirect_stdout(buf), redirect_stderr(buf):
            api.build_model(job["path"], out, template=os.environ.get("ANATOMORPH_TEMPLATE", "default"),
                            params=job.get("params") or {}, until=job.get("until"),
                            name=job["name"], cache=job.get("cache"),
                            orchestrate=job.get("orchestrate", "auto"))
    except AnatomorphError as e:
        reason = _one_line(e)
    except MemoryError:
        reason = _one_line(f"{job['path']}: {_limits.memory_message()}")
    except Exception as e:  # a bug: one line for the table, the traceback in the log file
        env = _limits.environment_error(e)
        reason = _one_line(env or f"{type(e).__name__}: {e}")
        tb = "" if env else traceback.format_exc()
    finally:
        _limits.on_hard_exit = None
    seconds = time.perf_counter() - t0
    from anatomorph.tasks.store import atomic_write_bytes

    if reason:
        text = (f"{time.ctime()}\ntarget {job['name']} ({job['path']}) failed: {reason}\n\n"
                f"--- log ---\n{buf.getvalue()}" + (f"\n--- traceback ---\n{tb}" if tb else ""))
        atomic_write_bytes(errlog, text.encode())
        return _result(job, "failed", seconds, reason=reason, log=errlog.name)
    if errlog.exists():
        errlog.unlink()  # an earlier failure of this target is fixed
    rep = json.loads((out / job["name"] / "report.json").read_text())
    return _result(job, "done", seconds, report=rep)


def _result(job: dict, status: str, seconds: float, *, reason: str = "", log: str = "",
            report: dict | None = None) -> dict:
    r: dict[str, Any] = {"index": job["index"], "name": job["name"], "input": job["path"],
                         "status": status, "seconds": round(seconds, 3), "reason": reason}
    if log:
        r["log"] = log
    if report is not None:
        steps = report.get("steps", [])
        conf = report.get("landmark_confidence") or {}
        r.update({
            "report": f"{job['name']}/report.html",
            "steps_ran": sum(s["status"] == "ran" for s in steps),
            "steps_reused": sum(s["status"] == "reused" for s in steps),
            "orchestrated_by_prefect": report.get("orchestrated_by_prefect"),
            "quality": {
                "orientation_confidence": (report.get("orientation") or {}).get("confidence"),
                "analysis_confidence": (report.get("analysis") or {}).get("confidence"),
                "needs_review": bool((report.get("analysis") or {}).get("needs_review")),
                "low_confidence_landmarks": sorted(k for k, v in conf.items() if v < LOW_LANDMARK_CONFIDENCE),
                "clean_watertight": (report.get("clean") or {}).get("watertight"),
                "head_cut": (report.get("headcut") or {}).get("cut"),
            },
        })
    return r


# -- the parent ------------------------------------------------------------------------

def default_jobs() -> int:
    try:
        return len(os.sched_getaffinity(0)) or 1
    except AttributeError:
        return os.cpu_count() or 1


def _fmt_eta(s: float) -> str:
    s = max(0, int(round(s)))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {s % 3600 // 60:02d} min"


@dataclass
class _Progress:
    n: int
    emit: Callable[[str], None]
    t0: float = field(default_factory=time.monotonic)
    ok: int = 0
    failed: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)

    def started(self, t: Target) -> None:
        with self.lock:
            self.emit(f"[{t.index}/{self.n}] {t.name} … started")

    def finished(self, r: dict) -> None:
        with self.lock:
            if r["status"] == "done":
                self.ok += 1
                self.emit(f"[{r['index']}/{self.n}] {r['name']} … done in {r['seconds']:.1f} s "
                          f"({r['steps_ran']} ran, {r['steps_reused']} reused)")
            else:
                self.failed += 1
                self.emit(f"[{r['index']}/{self.n}] {r['name']} … failed: {r['reason']}")
            k = self.ok + self.failed
            el = time.monotonic() - self.t0
            eta = f"ETA {_fmt_eta(el / k * (self.n - k))}" if k < self.n else f"finished in {el:.1f} s"
            self.emit(f"batch: {self.ok}/{self.n} done, {self.failed} failed, {eta}")


def _execute(targets: list[Target], job_of: Callable[[Target], dict], jobs: int,
             progress: _Progress, start_server: Callable[[], str] | None) -> dict[int, dict]:
    """Run the targets on a pool of ``jobs`` worker processes. Targets with nothing to
    compute are submitted first; ``start_server`` (if given) is called once before the
    first target that needs Prefect is submitted, and returns the API URL for them."""
    import multiprocessing as mp

    from anatomorph.flows._runtime import state_dir

    results: dict[int, dict] = {}
    by_index = {t.index: t for t in targets}
    fatal: dict[int, str] = {}  # target index -> why its worker ended itself
    pending = sorted(targets, key=lambda t: (t.needs_compute, t.index))
    url = ""
    ctx = mp.get_context("spawn")  # the parent may hold threads and Prefect state: no fork
    log_path = state_dir() / "batch-workers.log"
    log_path.parent.mkdir(parents=True, exist_ok=True)
    while pending:
        queue = ctx.Queue()
        started: set[int] = set()

        def reader() -> None:
            while True:
                msg = queue.get()
                if msg is None:
                    return
                if msg[0] == "fatal":  # the worker ends itself: a step exceeded its time limit
                    fatal[msg[1]] = msg[2]
                    continue
                started.add(msg[1])
                progress.started(by_index[msg[1]])

        th = threading.Thread(target=reader, daemon=True)
        th.start()
        pool = ProcessPoolExecutor(max_workers=min(jobs, len(pending)), mp_context=ctx,
                                   initializer=_worker_init, initargs=(queue, str(log_path)))
        futs = {}
        broken: list[Target] = []
        try:
            for t in pending:
                if t.needs_compute and not t.api_url and start_server is not None:
                    url = url or start_server()
                    t.api_url = url
                t.attempts += 1
                futs[pool.submit(run_target, job_of(t))] = t
            todo = set(futs)
            while todo:
                done, todo = wait(todo, return_when=FIRST_COMPLETED)
                for f in sorted(done, key=lambda f: futs[f].index):
                    t = futs[f]
                    try:
                        r = f.result()
                    except BrokenProcessPool:
                        broken.append(t)
                        continue
                    except Exception as e:  # could not even send the job: a bug
                        r = _result(job_of(t), "failed", 0.0, reason=_one_line(f"{type(e).__name__}: {e}"))
                    results[t.index] = r
                    progress.finished(r)
        except BaseException:
            for p in list(getattr(pool, "_processes", {}).values()):
                p.terminate()
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
            queue.put(None)
            th.join(timeout=5)
        # A worker process died (a crash in native code, out of memory): targets that had
        # not started are retried; one that was running when the pool broke is retried
        # once, then marked failed.
        pending = []
        for t in broken:
            if t.index not in started:
                t.attempts -= 1
            if t.index in fatal:  # killed over its time limit: not retried
                r = _result(job_of(t), "failed", 0.0, reason=_one_line(f"{t.path}: {fatal[t.index]}"),
                            log=f"{t.name}.error.log")
                results[t.index] = r
                progress.finished(r)
            elif t.attempts >= _MAX_ATTEMPTS:
                r = _result(job_of(t), "failed", 0.0,
                            reason="the worker process died while running this target (crash or out of memory)")
                results[t.index] = r
                progress.finished(r)
            else:
                pending.append(t)
        jobs = 1 if pending and len(broken) > 1 else jobs  # isolate the culprit
    return results


# -- Dask ------------------------------------------------------------------------------

_DASK_TOPIC = "anatomorph-batch-start"
_DASK_LOCK = threading.Lock()  # one target at a time per worker process (env, stdout)
_DASK_READY = False


class _DaskNotices:
    """Stands in for the start queue in a Dask worker: start notices go to the client
    as Dask events."""

    def put(self, msg) -> None:
        from distributed import get_worker

        get_worker().log_event(_DASK_TOPIC, list(msg))


def run_target_dask(job: dict) -> dict:
    """:func:`run_target` in a Dask worker (any number of threads: targets in one
    worker process run one after the other)."""
    global _QUEUE, _DASK_READY
    with _DASK_LOCK:
        if not _DASK_READY:
            from anatomorph.flows import _runtime

            _runtime.configure()
            _runtime.setup_logging()
            _DASK_READY = True
        _QUEUE = _DaskNotices()
        try:
            return run_target(job)
        finally:
            _QUEUE = None


def _dask_client(address: str, jobs: int):
    """``(client, cluster)``; ``cluster`` is the LocalCluster started for ``local``."""
    import logging

    from distributed import Client, LocalCluster

    from anatomorph.flows._runtime import state_dir
    from anatomorph.tasks.errors import AnatomorphError

    if address == "local":
        scratch = state_dir() / "dask"
        scratch.mkdir(parents=True, exist_ok=True)
        cluster = LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True, dashboard_address=None,
                               local_directory=str(scratch), silence_logs=logging.ERROR)
        return Client(cluster), cluster
    try:
        return Client(address, timeout="20s"), None
    except (OSError, TimeoutError, ValueError) as e:
        raise AnatomorphError(f"--dask {address}: cannot reach the Dask scheduler ({_one_line(e)})") from None


def _execute_dask(targets: list[Target], job_of: Callable[[Target], dict], jobs: int, address: str,
                  progress: _Progress, start_server: Callable[[], str] | None) -> dict[int, dict]:
    """Like :func:`_execute`, one Dask task per target."""
    import uuid

    from distributed import as_completed

    results: dict[int, dict] = {}
    by_index = {t.index: t for t in targets}
    client, cluster = _dask_client(address, jobs)
    seen: set[int] = set()

    def on_start(event) -> None:
        msg = event[1] if isinstance(event, tuple) else event
        i = int(msg[1])
        if i in by_index and i not in seen:
            seen.add(i)
            progress.started(by_index[i])

    try:
        client.subscribe_topic(_DASK_TOPIC, on_start)
        run = uuid.uuid4().hex[:8]
        futs = {}
        url = ""
        for t in sorted(targets, key=lambda t: (t.needs_compute, t.index)):
            if t.needs_compute and not t.api_url and start_server is not None:
                url = url or start_server()
                t.api_url = url
            t.attempts += 1
            futs[client.submit(run_target_dask, job_of(t), key=f"anatomorph-{run}-{t.index}", pure=False,
                               retries=_MAX_ATTEMPTS - 1)] = t
        for f in as_completed(list(futs)):
            t = futs[f]
            try:
                r = f.result()
            except Exception as e:  # the worker died twice, or the job could not be sent
                r = _result(job_of(t), "failed", 0.0, reason=_one_line(f"Dask: {type(e).__name__}: {e}"))
            results[t.index] = r
            progress.finished(r)
    finally:
        try:
            client.unsubscribe_topic(_DASK_TOPIC)
        except Exception:
            pass
        client.close()
        if cluster is not None:
            cluster.close()
    return results


def _summary_rows(results: list[dict]) -> list[list[str]]:
    rows = []
    for r in results:
        q = r.get("quality") or {}
        oc = q.get("orientation_confidence")
        ac = q.get("analysis_confidence")
        low = q.get("low_confidence_landmarks")
        rows.append([
            r["name"], r["status"], f"{r['seconds']:.1f}",
            f"{r['steps_ran']}/{r['steps_reused']}" if "steps_ran" in r else "-",
            f"{oc:.2f}" if isinstance(oc, (int, float)) else "-",
            f"{ac:.2f}" if isinstance(ac, (int, float)) else "-",
            "NEEDS REVIEW" if q.get("needs_review") else "",
            str(len(low)) if low is not None else "-",
            {True: "yes", False: "no"}.get(q.get("clean_watertight"), "-"),
            {True: "yes", False: "no"}.get(q.get("head_cut"), "-"),
            r.get("reason", ""),
        ])
    return rows


_COLUMNS = ["name", "status", "seconds", "ran/reused", "orient conf", "analysis conf", "review",
            "low-conf lm", "watertight", "head cut", "reason"]


def format_table(results: list[dict]) -> str:
    rows = [_COLUMNS] + _summary_rows(results)
    w = [max(len(r[i]) for r in rows) for i in range(len(_COLUMNS) - 1)]
    return "\n".join("  ".join(c.ljust(w[i]) for i, c in enumerate(r[:-1])) + "  " + r[-1]
                     for r in rows).rstrip() + "\n"


def index_html(summary: dict) -> str:
    e = html.escape
    body = []
    for r, row in zip(summary["targets"], _summary_rows(summary["targets"])):
        name = (f"<a href='{e(quote(r['report']))}'>{e(r['name'])}</a>" if r.get("report")
                else e(r["name"]))
        reason = e(row[-1]) + (f" (<a href='{e(quote(r['log']))}'>log</a>)" if r.get("log") else "")
        cells = [name, f"<span class='{e(r['status'])}'>{e(row[1])}</span>"] + [e(c) for c in row[2:-1]]
        body.append("<tr>" + "".join(f"<td>{c}</td>" for c in cells)
                    + f"<td>{reason}</td><td><code>{e(r['input'])}</code></td></tr>")
    c = summary["counts"]
    head = "".join(f"<th>{e(h)}</th>" for h in _COLUMNS + ["input"])
    return f"""<!doctype html><html><head><meta charset="utf-8"><title>anatomorph batch</title>
<style>body{{font-family:sans-serif;margin:2em}}table{{border-collapse:collapse}}td,th{{border:1px solid #ccc;padding:2px 8px}}
.done{{color:#070}}.failed{{color:#b00;font-weight:bold}}</style></head><body>
<h1>anatomorph batch</h1>
<p>folder <code>{e(summary['dir'])}</code>, {e(summary['finished'])}: {c['done']} of {c['total']} done,
{c['failed']} failed, {summary['seconds']:.1f} s with {summary['jobs']} jobs (exit code {summary['exit_code']})</p>
<table><tr>{head}</tr>{''.join(body)}</table>
<p>ran/reused: pipeline steps computed / taken from the cache; analysis conf: the face-prior
check of the head, frame and landmarks; review: NEEDS REVIEW where it was below its threshold
and the run went on because <code>analysis.accept_low_confidence</code> was set; low-conf lm:
landmarks with confidence below {LOW_LANDMARK_CONFIDENCE}.</p>
</body></html>
"""


def exit_code(results: Sequence[dict]) -> int:
    ok = sum(r["status"] == "done" for r in results)
    return EXIT_ALL_OK if ok == len(results) else EXIT_ALL_FAILED if ok == 0 else EXIT_SOME_FAILED


def run_batch(folder: str | Path, out: str | Path, *, jobs: int | None = None, cache: str | None = None,
              params: Mapping[str, Mapping[str, Any]] | None = None, recursive: bool = False,
              orchestrate: str = "auto", emit: Callable[[str], None] | None = None, dask: str | None = None,
              until: str | None = None) -> dict:
    """Run every scan in ``folder``; returns the summary (also written to OUT).
    ``params``: ``{step: {parameter: value}}`` as for :func:`anatomorph.flows.api.build_model`;
    ``dask``: a Dask scheduler address, or ``"local"`` (see :func:`_execute_dask`)."""
    from anatomorph.flows import _runtime
    from anatomorph.flows.api import resolve_params
    from anatomorph.flows.build_model import STEPS
    from anatomorph.tasks.store import Store, atomic_write_bytes
    from anatomorph.tasks.errors import AnatomorphError

    emit = emit or (lambda s: print(s, file=sys.stderr, flush=True))
    params = {k: dict(v) for k, v in (params or {}).items()}
    # what each worker's build_model will use (checked here, once, for the whole batch)
    run_params = resolve_params(os.environ.get("ANATOMORPH_TEMPLATE", "default"), params, STEPS)
    folder, out = Path(folder), Path(out)
    if not folder.is_dir():
        raise AnatomorphError(f"{folder}: {'not a folder' if folder.exists() else 'no such folder'}")
    store = Store(cache) if cache else Store()
    paths = discover(folder, recursive=recursive, exclude=[out, store.root])
    if not paths:
        from anatomorph.tasks.target.ingest.core import SUPPORTED

        raise AnatomorphError(f"{folder}: no mesh files ({', '.join(SUPPORTED)}) in this folder"
                              + ("" if recursive else " (use --recursive for sub-folders)"))
    names = target_names(paths)
    targets = [Target(i + 1, n, str(p)) for i, (n, p) in enumerate(zip(names, paths))]
    jobs = max(1, min(jobs or default_jobs(), len(targets)))
    user_url = os.environ.get("PREFECT_API_URL", "")
    t0 = time.monotonic()
    if user_url:
        for t in targets:
            t.api_url = user_url
    elif orchestrate == "always":
        pass  # all need the batch server
    else:
        for t in targets:
            t.needs_compute = needs_compute(t.path, t.name, store, run_params, until, out)
    n_compute = sum(t.needs_compute for t in targets)
    where = f"Dask {dask}" if dask and dask != "local" else f"{jobs} {'Dask workers' if dask else 'jobs'}"
    emit(f"batch: {len(targets)} scans in {folder}, {where}, cache {store.root}; "
         f"{n_compute} to compute, {len(targets) - n_compute} answered from the cache")
    server = None

    def start_server() -> str:
        nonlocal server
        emit("batch: starting a temporary Prefect API server for this batch")
        server = _runtime.LocalServer()
        return server.start()

    def job_of(t: Target) -> dict:
        if dask:  # other processes, maybe other machines: absolute paths, the cache named
            return {"index": t.index, "name": t.name, "path": str(Path(t.path).resolve()),
                    "out": str(out.resolve()), "cache": str(store.root.resolve()), "params": params,
                    "orchestrate": orchestrate, "api_url": t.api_url, "until": until}
        return {"index": t.index, "name": t.name, "path": t.path, "out": str(out), "cache": cache,
                "params": params, "orchestrate": orchestrate, "api_url": t.api_url, "until": until}

    out.mkdir(parents=True, exist_ok=True)
    progress = _Progress(len(targets), emit)
    started = time.strftime("%Y-%m-%d %H:%M:%S")
    try:
        if dask:
            res = _execute_dask(targets, job_of, jobs, dask, progress, None if user_url else start_server)
        else:
            res = _execute(targets, job_of, jobs, progress, None if user_url else start_server)
    finally:
        if server is not None:
            server.stop()
    results = [res[t.index] for t in targets]
    code = exit_code(results)
    summary = {
        "dir": str(folder), "out": str(out), "cache": str(store.root), "started": started,
        "finished": time.strftime("%Y-%m-%d %H:%M:%S"), "seconds": round(time.monotonic() - t0, 3),
        "jobs": jobs, "dask": dask or None, "exit_code": code,
        "counts": {"total": len(results), "done": sum(r["status"] == "done" for r in results),
                   "failed": sum(r["status"] == "failed" for r in results)},
        "targets": results,
    }
    atomic_write_bytes(out / "summary.json", (json.dumps(summary, indent=2, ensure_ascii=False) + "\n").encode())
    atomic_write_bytes(out / "index.html", index_html(summary).encode())
    return summary
