"""anatomorph: a simulatable anatomical face model from one head surface mesh.

From Python::

    import anatomorph

    res = anatomorph.build_model("scan.ply", "out")   # -> anatomorph.Result
    print(res.folder, res.warnings)
    anatomorph.simulate(res.folder, "smile")

The package is the project tree installed under one name: ``anatomorph.flows`` (the
DAGs' wiring, the CLI), ``anatomorph.tasks`` (one folder per step, shared libraries),
``anatomorph.templates`` (the template's data tables). The API names below load on first
use, so ``import anatomorph`` stays cheap (no Prefect, no numpy).
"""

from __future__ import annotations

from pathlib import Path as _Path

__version__ = "0.1.0"

_here = _Path(__file__).resolve().parent
if not (_here / "tasks").is_dir() and (_here.parent / "tasks" / "steps.py").is_file():
    # a source checkout: the sub-packages are the top-level folders beside this one
    # (an install copies them into this folder; see pyproject.toml's package-dir)
    __path__.append(str(_here.parent))

_API = ("Result", "build_model", "rerun", "batch", "simulate", "rig", "build_template")
__all__ = [*_API, "__version__"]


def __getattr__(name: str):
    if name in _API:
        from anatomorph.flows import api

        return getattr(api, name)
    raise AttributeError(f"module 'anatomorph' has no attribute {name!r}")
