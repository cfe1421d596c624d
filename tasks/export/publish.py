"""Write a target's user-facing outputs into ``OUT/<name>/``.

Outputs are copied out of the store (the store stays the single source of truth); each
file is written atomically, and the folder is only created once everything it will hold
exists in the store, so a failed run leaves nothing half-written behind. Files a person
edits in the output folder (later: landmarks.json, curves.json) are never overwritten by
this function unless the run produced them.
"""

from __future__ import annotations

import html
import json
import re
from pathlib import Path
from typing import Any, Mapping

from tasks._store import Ref, Store, atomic_write_bytes, canonical_json

_SAFE = re.compile(r"[^A-Za-z0-9._-]+")


def safe_name(name: str) -> str:
    """A folder name that cannot escape OUT: letters, digits, '.', '_', '-' only."""
    s = _SAFE.sub("_", name).strip("._") or "target"
    return s[:120]


def publish(store: Store, out_dir: str | Path, name: str, files: Mapping[str, Ref],
            report: Mapping[str, Any]) -> Path:
    """Copy ``files`` (output file name -> Ref) and the report into ``out_dir/name``."""
    out = Path(out_dir) / safe_name(name)
    blobs = {fname: store.get_bytes(ref) for fname, ref in files.items()}  # verified first
    out.mkdir(parents=True, exist_ok=True)
    for fname, data in blobs.items():
        if Path(fname).is_absolute() or ".." in Path(fname).parts:
            raise ValueError(f"output file name {fname!r} would leave {out}")
        dest = out / fname
        dest.parent.mkdir(parents=True, exist_ok=True)
        if not (dest.exists() and dest.stat().st_size == len(data) and dest.read_bytes() == data):
            atomic_write_bytes(dest, data)
    atomic_write_bytes(out / "report.json", json.dumps(json.loads(canonical_json(report)), indent=2).encode())
    atomic_write_bytes(out / "report.html", report_html(report).encode())
    return out


def report_html(report: Mapping[str, Any]) -> str:
    """A small self-contained HTML page: steps (ran/reused, seconds, why) and figures."""
    e = html.escape
    rows = "".join(
        f"<tr><td>{e(s['step'])}</td><td class='{e(s['status'])}'>{e(s['status'])}</td>"
        f"<td>{s['seconds']:.3f}</td><td>{e(s.get('why', ''))}</td></tr>"
        for s in report.get("steps", []))
    sections = []
    for title, obj in report.items():
        if title in ("steps", "name", "input"):
            continue
        if isinstance(obj, Mapping):
            body = "".join(f"<tr><td>{e(str(k))}</td><td>{e(json.dumps(v))}</td></tr>" for k, v in obj.items())
            sections.append(f"<h2>{e(title)}</h2><table>{body}</table>")
    return f"""<!doctype html><html><head><meta charset="utf-8"><title>anatomorph: {e(str(report.get('name', '')))}</title>
<style>body{{font-family:sans-serif;margin:2em}}table{{border-collapse:collapse}}td,th{{border:1px solid #ccc;padding:2px 8px}}
.ran{{color:#a60}}.reused{{color:#06a}}</style></head><body>
<h1>anatomorph — {e(str(report.get('name', '')))}</h1>
<p>input: <code>{e(str(report.get('input', '')))}</code></p>
<h2>steps</h2><table><tr><th>step</th><th>status</th><th>seconds</th><th>why it ran</th></tr>{rows}</table>
{''.join(sections)}
</body></html>
"""
