"""Process set-up for Prefect: where its state lives, quiet logs, the API to talk to.

Call :func:`configure` before anything imports ``prefect`` (its settings are read at
import). With ``PREFECT_API_URL`` set (a standing server, e.g. ``anatomorph dashboard``)
runs report there. Without it, :func:`prefect_api` starts a private temporary server on
127.0.0.1 for the duration of the run (what Prefect itself would do, but with its output
sent to a log file rather than the terminal), backed by SQLite under the state folder —
never in the source tree.
"""

from __future__ import annotations

import atexit
import logging
import os
import socket
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

ENV_STATE = "ANATOMORPH_STATE"


def state_dir() -> Path:
    env = os.environ.get(ENV_STATE)
    if env:
        return Path(env).expanduser().resolve()
    base = os.environ.get("XDG_STATE_HOME") or os.path.join(os.path.expanduser("~"), ".local", "state")
    return Path(base) / "anatomorph"


def configure(verbose: bool = False) -> None:
    """Set Prefect's environment defaults (an explicit user setting always wins)."""
    home = state_dir() / "prefect"
    home.mkdir(parents=True, exist_ok=True)
    d = os.environ.setdefault
    d("PREFECT_HOME", str(home))
    d("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    d("PREFECT_SERVER_UI_SHOW_PROMOTIONAL_CONTENT", "false")
    d("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "180")
    d("PREFECT_SERVER_LOGGING_LEVEL", "WARNING")
    d("PREFECT_LOGGING_LEVEL", "INFO")  # what reaches the API (dashboard)
    # The terminal shows anatomorph's own log; Prefect's console handler only shows
    # critical messages (a failing task would otherwise print its traceback there).
    d("PREFECT_LOGGING_HANDLERS_CONSOLE_LEVEL", "INFO" if verbose else "CRITICAL")
    d("PREFECT_LOGGING_ROOT_LEVEL", "ERROR")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LocalServer:
    """A Prefect API server in a subprocess on 127.0.0.1, its output in a log file.

    Default: a temporary one (a free port, no UI, only the services an ephemeral server
    runs, the shared state database). ``ui=True`` makes it a full server — the UI, the
    scheduler and the other services — with its own SQLite database ``database`` (what
    ``anatomorph dashboard`` runs, and what a served deployment needs for its schedule).
    """

    def __init__(self, *, ui: bool = False, port: int | None = None, database: str | Path | None = None,
                 log_name: str = "server.log") -> None:
        self.proc: subprocess.Popen | None = None
        self.url = ""
        self.ui = ui
        self.port = port
        self.database = Path(database) if database else None
        self.log_path = state_dir() / "prefect" / log_name

    @property
    def ui_url(self) -> str:
        return self.url[: -len("/api")] if self.url.endswith("/api") else self.url

    def start(self, timeout: float | None = None) -> str:
        import httpx

        timeout = timeout or float(os.environ.get("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "180"))
        port = self.port or _free_port()
        self.url = f"http://127.0.0.1:{port}/api"
        if self.ui:
            env = {**os.environ, "PREFECT_UI_ENABLED": "1", "PREFECT_SERVER_UI_ENABLED": "1",
                   "PREFECT_UI_API_URL": self.url, "PREFECT__SERVER_FINAL": "1"}
            env.pop("PREFECT__SERVER_EPHEMERAL", None)
        else:
            env = {**os.environ, "PREFECT_UI_ENABLED": "0", "PREFECT__SERVER_EPHEMERAL": "1",
                   "PREFECT__SERVER_FINAL": "1"}
        if self.database:
            self.database.parent.mkdir(parents=True, exist_ok=True)
            env["PREFECT_SERVER_DATABASE_CONNECTION_URL"] = f"sqlite+aiosqlite:///{self.database}"
        env.pop("PREFECT_API_URL", None)
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        logf = open(self.log_path, "ab")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "uvicorn", "--factory", "prefect.server.api.server:create_app",
             "--host", "127.0.0.1", "--port", str(port), "--log-level", "error", "--lifespan", "on"],
            env=env, stdout=logf, stderr=logf, stdin=subprocess.DEVNULL, start_new_session=True)
        logf.close()
        atexit.register(self.stop)
        t0 = time.monotonic()
        with httpx.Client(timeout=2.0) as client:
            while time.monotonic() - t0 < timeout:
                if self.proc.poll() is not None:
                    raise RuntimeError(f"the temporary Prefect server exited (code {self.proc.returncode}); "
                                       f"see {self.log_path}")
                try:
                    if client.get(f"{self.url}/health").status_code == 200:
                        return self.url
                except httpx.HTTPError:
                    pass
                time.sleep(0.05)
        self.stop()
        raise RuntimeError(f"the temporary Prefect server did not start within {timeout:.0f} s; see {self.log_path}")

    def stop(self) -> None:
        if self.proc and self.proc.poll() is None:
            flush_prefect()
            # what Prefect's background services still try to send once the server is
            # gone fails; that is shutdown noise ("Service 'EventsWorker' failed"), not
            # an error of the run
            logging.getLogger("prefect._internal.concurrency").setLevel(logging.CRITICAL)
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.proc = None


_SERVER: LocalServer | None = None


def flush_prefect() -> None:
    """Send Prefect's queued logs and events before its server goes away."""
    if "prefect" not in sys.modules:
        return
    try:
        from prefect.events.worker import EventsWorker
        from prefect.logging.handlers import APILogWorker

        APILogWorker.drain_all(timeout=5)
        EventsWorker.drain_all(timeout=5)
    except Exception:  # best effort: never fail a finished run over telemetry
        pass


@contextmanager
def prefect_api() -> Iterator[str]:
    """Make sure Prefect has an API for the duration of the block; yields its URL.

    ``PREFECT_API_URL`` in the environment (read now, not only when Prefect was
    imported) wins; otherwise a private temporary server is started once per process.
    """
    global _SERVER
    from prefect.settings import PREFECT_API_URL, temporary_settings

    url = os.environ.get("PREFECT_API_URL", "")
    if not url:
        if _SERVER is None or _SERVER.proc is None:
            _SERVER = LocalServer()
            _SERVER.start()
        url = _SERVER.url
    with temporary_settings(updates={PREFECT_API_URL: url}):
        yield url


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever ``sys.stderr`` is at the time (tests swap it)."""

    def emit(self, record: logging.LogRecord) -> None:
        self.stream = sys.stderr
        super().emit(record)


def setup_logging() -> None:
    """The ``anatomorph`` logger's messages to stderr, bare (one line each)."""
    log = logging.getLogger("anatomorph")
    log.setLevel(logging.INFO)
    log.propagate = False
    if not any(isinstance(h, _StderrHandler) for h in log.handlers):
        h = _StderrHandler()
        h.setFormatter(logging.Formatter("%(message)s"))
        log.addHandler(h)
