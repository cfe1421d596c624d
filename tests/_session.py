"""Test-session set-up, loaded as a pytest plugin (``-p tests._session`` in pyproject)
before any test module imports Prefect: a throw-away state folder (Prefect's database
included) and one temporary Prefect server shared by the tests that need it."""

from __future__ import annotations

import os
import tempfile

import pytest

from pathlib import Path

_TMP = Path(tempfile.mkdtemp(prefix="anatomorph-test-"))
os.environ["ANATOMORPH_STATE"] = str(_TMP / "state")
os.environ.pop("PREFECT_API_URL", None)
os.environ.pop("PREFECT_HOME", None)
# every run in the tests uses the coarse template (flows/build_template.py PROFILES), built
# once per session into the session store
os.environ["ANATOMORPH_TEMPLATE"] = "coarse"

# Tests never write into a real cache: the session gets its own store, whose sources/
# links to the checkout's cache/sources so the pinned wheels are downloaded only once
# per machine (CI: once per run).
from anatomorph.tasks.store import default_root  # noqa: E402

_SOURCES = Path(os.environ.get("ANATOMORPH_TEST_SOURCES") or default_root() / "sources")
_SOURCES.mkdir(parents=True, exist_ok=True)
os.environ["ANATOMORPH_CACHE"] = str(_TMP / "cache")
(_TMP / "cache").mkdir()
(_TMP / "cache" / "sources").symlink_to(_SOURCES, target_is_directory=True)

from anatomorph.flows import _runtime  # noqa: E402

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
def sources_dir():
    """The folder holding the unpacked pinned sources, shared by the whole session."""
    return _SOURCES


@pytest.fixture(scope="session")
def coarse_template():
    """Skin and bones of the default template, built once per session at a coarse bone
    grid (4 mm) into the session store: ``(store, outputs)`` (the muscle step's own tests
    build muscles from these)."""
    from anatomorph.tasks.steps import run_context
    from anatomorph.tasks.store import Store
    from anatomorph.tasks.sources.task import pin_params, sources
    from anatomorph.tasks.template.bones.task import template_bones
    from anatomorph.tasks.template.skin.task import template_skin

    store = Store()
    with run_context(store, "template-coarse", mode="direct"):
        anny = sources(**pin_params("anny"))["manifest"]
        myo = sources(**pin_params("myo-sim"))["manifest"]
        skin = template_skin(sources=anny)
        bones = template_bones(skin=skin["skin"], landmarks=skin["landmarks"], parts=skin["parts"],
                               sources={"anny": anny, "myo-sim": myo}, grid_mm=4.0)
    return store, {"skin": bones["skin"], "landmarks": skin["landmarks"], "parts": skin["parts"],
                   "mirror": skin["mirror"], "cranium": bones["cranium"], "jaw": bones["jaw"]}
