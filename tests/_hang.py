"""A step that never ends, in the processes a test starts (subprocesses, spawned batch
workers): for tests that need a step still running when they act (a time limit, a kill),
whatever the machine's speed. The processes take it from a ``sitecustomize`` on their
``PYTHONPATH``, after the checkout so that it patches the checkout's modules."""

from __future__ import annotations

import os
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_SITE = """\
# written by tests/_hang.py for one test: {module}.{func} never ends in this process
import time
import {module} as _m


def _never_ends(*a, **k):
    while True:  # in Python, so that a step's time limit can interrupt it
        time.sleep(0.01)


_m.{func} = _never_ends
"""


def never_ending_pythonpath(folder: Path, module: str = "anatomorph.tasks.target.clean.core", func: str = "clean_mesh") -> str:
    """Write the ``sitecustomize`` into ``folder`` and return the ``PYTHONPATH`` that
    makes new Python processes load it."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "sitecustomize.py").write_text(_SITE.format(module=module, func=func))
    return os.pathsep.join([str(ROOT), str(folder)])
