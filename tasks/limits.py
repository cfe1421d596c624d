"""Run limits: a per-step time limit, a memory guard, and one-line messages for the
environment errors a user can fix (disk full, read-only folder).

Time limit
----------
``ANATOMORPH_STEP_TIMEOUT`` (seconds; ``anatomorph run/batch --step-timeout``; default
:data:`DEFAULT_STEP_TIMEOUT`, ``0`` = none) bounds every step that computes (a cache hit
is never timed). :func:`step_guard` enforces it in three stages, so a step can neither
run on nor leave anything half-written (objects and records are written atomically by
:mod:`tasks.store`; a step's record is only written after it returned):

1. at the limit, :class:`StepTimeout` is raised inside the step's own thread (delivered
   at the next Python bytecode; the normal error path then prints one line);
2. if the step is stuck in native code and has not unwound ``grace`` seconds later, a
   watchdog thread prints the same line and ends the process (``os._exit``, exit code
   :data:`EXIT_TIMEOUT`);
3. if even that thread cannot run (native code holding the GIL), :mod:`faulthandler`'s
   C-level watchdog ends the process ``grace`` seconds after that, writing the stacks to
   ``$ANATOMORPH_STATE/step-timeout.log``.

Memory guard
------------
``ANATOMORPH_MAX_MEMORY`` (GB; ``--max-memory``) sets ``RLIMIT_AS`` of the process
(:func:`apply_memory_limit`; batch workers apply it too), so an allocation beyond it
raises ``MemoryError``, which :func:`step_guard` turns into :class:`StepMemoryError`
naming the step and the limit.
"""

from __future__ import annotations

import ctypes
import errno
import faulthandler
import os
import sys
import threading
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator

from anatomorph.tasks.errors import StepError

ENV_TIMEOUT = "ANATOMORPH_STEP_TIMEOUT"
ENV_MEMORY = "ANATOMORPH_MAX_MEMORY"
#: default per-step time limit (s): generous, only there to stop a hang
DEFAULT_STEP_TIMEOUT = 1800.0
#: exit code of a process ended by the watchdog (the same as a one-line error)
EXIT_TIMEOUT = 2


class StepTimeout(StepError):
    """A step ran longer than the per-step time limit."""


class StepMemoryError(StepError):
    """A step needed more memory than the process may have."""


def _env_number(name: str, what: str) -> tuple[str, float | None]:
    """``(raw text, its value)`` of a numeric environment setting (value None when unset);
    text that is no number is one clear error naming ``what``."""
    raw = os.environ.get(name, "").strip()
    if not raw:
        return raw, None
    try:
        return raw, float(raw)
    except ValueError:
        from anatomorph.tasks.errors import AnatomorphError

        raise AnatomorphError(f"{what}={raw!r}: not a number") from None


def step_timeout() -> float:
    """The per-step limit in seconds from the environment; 0 means none."""
    _, v = _env_number(ENV_TIMEOUT, f"{ENV_TIMEOUT} (seconds)")
    return DEFAULT_STEP_TIMEOUT if v is None else max(0.0, v)


def timeout_message(step: str, limit: float) -> str:
    return (f"step {step} exceeded the time limit of {limit:g} s (--step-timeout or "
            f"${ENV_TIMEOUT}); nothing of it was kept")


#: called with the one-line message just before the watchdog ends the process (batch
#: workers use it to tell the parent why the target failed)
on_hard_exit: Callable[[str], None] | None = None


def _async_raise(thread_id: int, exc: type[BaseException]) -> bool:
    n = ctypes.pythonapi.PyThreadState_SetAsyncExc(ctypes.c_ulong(thread_id), ctypes.py_object(exc))
    if n > 1:  # should not happen: undo
        ctypes.pythonapi.PyThreadState_SetAsyncExc(ctypes.c_ulong(thread_id), None)
        return False
    return n == 1


def _state_log() -> Path:
    base = os.environ.get("ANATOMORPH_STATE") or os.path.join(os.path.expanduser("~"), ".local", "state",
                                                              "anatomorph")
    return Path(base).expanduser() / "step-timeout.log"


_FH_FILE = None  # faulthandler needs an open file that outlives the call


class _Interrupt(BaseException):
    """Raised asynchronously in a step's thread at its time limit; a BaseException so
    that no ``except Exception`` in a step can swallow it."""


@contextmanager
def step_guard(step: str, limit: float | None = None, grace: float | None = None) -> Iterator[None]:
    """Run the body under the time limit (see module docstring) and turn ``MemoryError``
    into :class:`StepMemoryError`."""
    global _FH_FILE
    limit = step_timeout() if limit is None else limit
    if not limit:
        try:
            yield
        except MemoryError:
            raise StepMemoryError(memory_message(step)) from None
        return
    grace = max(5.0, 0.1 * limit) if grace is None else grace
    tid = threading.get_ident()
    done = threading.Event()
    lock = threading.Lock()
    state = {"running": True, "fired": False}
    msg = timeout_message(step, limit)

    def watch() -> None:
        if done.wait(limit):
            return
        with lock:
            if not state["running"]:
                return
            state["fired"] = True
            _async_raise(tid, _Interrupt)
        if done.wait(grace):
            return
        try:  # stuck in native code: end the process with the one line
            if on_hard_exit is not None:
                on_hard_exit(msg)
        finally:
            os.write(2, f"anatomorph: error: {msg}\n".encode())
            os._exit(EXIT_TIMEOUT)

    fh = False
    try:
        p = _state_log()
        p.parent.mkdir(parents=True, exist_ok=True)
        if _FH_FILE is None or _FH_FILE.closed:
            _FH_FILE = open(p, "a")
        faulthandler.dump_traceback_later(limit + 2 * grace + 1.0, exit=True, file=_FH_FILE)
        fh = True
    except (OSError, RuntimeError, ValueError):
        pass
    threading.Thread(target=watch, name=f"anatomorph-timeout-{step}", daemon=True).start()
    try:
        try:
            yield
        finally:
            with lock:
                state["running"] = False
                if state["fired"]:  # not delivered yet (the step returned just in time): cancel
                    ctypes.pythonapi.PyThreadState_SetAsyncExc(ctypes.c_ulong(tid), None)
            done.set()
            if fh:
                faulthandler.cancel_dump_traceback_later()
    except _Interrupt:
        raise StepTimeout(msg) from None
    except MemoryError:
        raise StepMemoryError(memory_message(step)) from None


# -- memory ----------------------------------------------------------------------------

def memory_limit_gb() -> float | None:
    raw, v = _env_number(ENV_MEMORY, f"--max-memory / {ENV_MEMORY} (GB)")
    if v is None:
        return None
    if v <= 0:
        from anatomorph.tasks.errors import AnatomorphError

        raise AnatomorphError(f"--max-memory must be above 0 GB, got {raw}")
    return v


def _memory_note() -> str:
    gb = os.environ.get(ENV_MEMORY, "").strip()
    return (f" (the limit is {gb} GB of address space: --max-memory or ${ENV_MEMORY})" if gb
            else " (the machine has no more memory to give)")


def apply_memory_limit(gb: float | None = None) -> float | None:
    """Set ``RLIMIT_AS`` (soft limit) to ``gb`` (default: from the environment); returns
    the limit applied, or None."""
    import resource

    gb = memory_limit_gb() if gb is None else gb
    if gb is None:
        return None
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    want = int(gb * (1 << 30))
    if hard != resource.RLIM_INFINITY:
        want = min(want, hard)
    resource.setrlimit(resource.RLIMIT_AS, (want, hard))
    return gb


def memory_message(step: str | None = None) -> str:
    where = f"step {step}" if step else "the run"
    return f"{where} ran out of memory{_memory_note()}"


# -- environment errors ----------------------------------------------------------------

#: errno -> what the user should do about it
_ENV_ERRNOS = {
    errno.ENOSPC: "free some space, or choose another folder with --out / --cache",
    errno.EDQUOT: "free some space, or choose another folder with --out / --cache",
    errno.EROFS: "choose a writable folder with --out / --cache",
    errno.EACCES: "no permission to write there; choose another folder with --out / --cache",
    errno.EPERM: "no permission to write there; choose another folder with --out / --cache",
    errno.ENOTDIR: "a part of the path is a file, not a folder",
    errno.EEXIST: "a file of that name is in the way",
    errno.ENAMETOOLONG: "the path is too long",
    errno.EMFILE: "too many open files",
    errno.EIO: "input/output error of the disk",
}


def environment_error(e: BaseException) -> str | None:
    """A one-line message for an ``OSError`` the user can fix (disk full, read-only or
    missing folder), or None for anything else (a bug)."""
    if not isinstance(e, OSError) or e.errno not in _ENV_ERRNOS:
        return None
    what = e.strerror or os.strerror(e.errno)
    where = e.filename if e.filename is not None else "writing the results"
    return f"{where}: {what}; {_ENV_ERRNOS[e.errno]}"
