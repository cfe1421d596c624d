"""Test-session set-up, loaded as a pytest plugin (``-p tests._session`` in pyproject)
before any test module imports Prefect: a throw-away state folder (Prefect's database
included) and one temporary Prefect server shared by the tests that need it."""

from __future__ import annotations

import os
import tempfile

import pytest

_STATE = tempfile.mkdtemp(prefix="anatomorph-test-state-")
os.environ["ANATOMORPH_STATE"] = _STATE
os.environ.pop("PREFECT_API_URL", None)
os.environ.pop("PREFECT_HOME", None)

from flows import _runtime  # noqa: E402

_runtime.configure()


@pytest.fixture(scope="session")
def prefect_server():
    """A temporary Prefect API server for the whole session; its URL is exported as
    ``PREFECT_API_URL`` while the fixture is active (what ``anatomorph dashboard`` users
    get), so flows run orchestrated and subprocesses can share it."""
    srv = _runtime.LocalServer()
    url = srv.start()
    os.environ["PREFECT_API_URL"] = url
    try:
        yield url
    finally:
        _runtime.flush_prefect()
        os.environ.pop("PREFECT_API_URL", None)
        srv.stop()


@pytest.fixture(scope="session")
def sources_cache():
    """A store root whose ``sources/`` holds the pinned wheels, shared by the session
    (``ANATOMORPH_TEST_SOURCES`` or the checkout's cache/ so that developers download
    once; CI downloads once per run)."""
    from tasks._store import default_root

    root = os.environ.get("ANATOMORPH_TEST_SOURCES") or str(default_root())
    return root
