"""The template's data tables: landmark and curve definitions, the muscle and
tissue-depth tables, the simulation presets. Installed as package data of
``anatomorph.templates``; steps name these files as inputs of their cache keys, so an
edit re-runs what reads them."""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path


def template_file(name: str) -> Path:
    """Path of ``name`` (a file or folder of this package, e.g. ``"muscles.json"``,
    ``"presets"``). A filesystem path: the package is installed unzipped (wheel or
    source checkout), which the steps rely on to hash and read the files."""
    p = Path(str(files(__name__).joinpath(name)))
    if not p.exists():
        raise FileNotFoundError(f"{p}: template data file missing from the anatomorph install")
    return p
