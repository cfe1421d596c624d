"""The output folder of a target, ``OUT/<name>/``, as a place a person edits.

``run.json`` records how the folder was made (the scan and its digest, the ``--set``
parameters) and the digest of each editable file as anatomorph last wrote it. A later
``anatomorph run`` of the same scan into the same folder, or ``anatomorph rerun OUT/<name>``,
finds the files a person changed and feeds them to the flow as edits; the steps before the
edited result are reused, the ones after it run again. An edit stays in force on later runs
(the file is rewritten in normalised form and marked edited) until the person deletes the
file, which brings the detected result back.

When the scan itself changed, earlier edits no longer fit it (curve points are faces of the
old mesh): they are set aside as ``<file>.stale.json`` with a warning, never silently lost.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from anatomorph.tasks.steps import FileInput
from anatomorph.tasks.store import atomic_write_bytes, sha256_file

RUN_FILE = "run.json"
#: editable file -> the flow's edit key
EDITABLE = {"landmarks.json": "landmarks", "curves.json": "curves"}


def read_run_record(folder: Path) -> dict | None:
    p = Path(folder) / RUN_FILE
    if not p.exists():
        return None
    try:
        rec = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return rec if isinstance(rec, dict) else None


def find_edits(folder: Path, scan_digest: str) -> dict[str, FileInput]:
    """Edited files in ``folder`` that apply to the scan with ``scan_digest``."""
    folder = Path(folder)
    rec = read_run_record(folder)
    if rec is None:
        return {}
    written = rec.get("written", {})
    edited = rec.get("edited", {})
    edits: dict[str, FileInput] = {}
    for fname, key in EDITABLE.items():
        p = folder / fname
        if not p.is_file():
            continue
        changed = fname in written and sha256_file(p) != written[fname]
        if not (changed or edited.get(fname)):
            continue
        if rec.get("scan_digest") != scan_digest:
            stale = p.with_name(p.stem + ".stale.json")
            p.replace(stale)
            print(f"anatomorph: warning: the scan changed since {fname} was edited; the edit is set "
                  f"aside as {stale} and the file is detected anew", file=sys.stderr)
            continue
        edits[key] = FileInput.of(p)
    return edits


def write_run_record(folder: Path, *, scan: str, scan_digest: str, name: str, params: dict,
                     edits: dict[str, FileInput], kind: str, until: str | None = None) -> None:
    folder = Path(folder)
    applied = set(edits)
    rec = {
        "kind": kind,
        "scan": scan,
        "scan_digest": scan_digest,
        "name": name,
        "params": params,
        "until": until,
        "written": {f: sha256_file(folder / f) for f in EDITABLE if (folder / f).is_file()},
        "edited": {f: True for f, k in EDITABLE.items() if k in applied},
        "note": "written by anatomorph; edit landmarks.json / curves.json, then run "
                "`anatomorph rerun` on this folder",
    }
    atomic_write_bytes(folder / RUN_FILE, (json.dumps(rec, indent=2) + "\n").encode())
