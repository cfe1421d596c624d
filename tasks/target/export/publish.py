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
import math
import re
from pathlib import Path
from typing import Any, Iterable, Mapping
from urllib.parse import quote

from anatomorph.tasks.store import Ref, Store, atomic_write_bytes, canonical_json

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
    atomic_write_bytes(out / "report.html", report_html(report, files=sorted(blobs)).encode())
    return out


# ------------------------------------------------------------------ report.html
#: the pictures a person looks at, in page order: file name -> (title, what to check in it)
PICTURES = (
    ("analysis.png", "face analysis",
     "The face detector's view with the published landmarks (red: the rules' points, or the "
     "detector's where a rule's point was elsewhere; see the warnings) and the detector's "
     "points (green). Check that both sit on the eyes, nose, mouth and chin and agree; where "
     "they part, the analysis is unsure."),
    ("curves.png", "landmarks and curves (front, side)",
     "Check that every landmark sits on its feature and that the eye, nose, mouth, jaw and "
     "profile curves follow the face. If not, edit landmarks.json / curves.json here and "
     "run `anatomorph rerun` on this folder."),
    ("curves_2d.png", "curve transfer (2-D)",
     "The template's curves (left) moved onto this head's image (right): the two should look "
     "alike, with no curve folded, crossed or thrown off the face."),
    ("surface.png", "surface morph: distance to the scan",
     "The template skin fitted to the scan, coloured by its distance to it. Bright spots on "
     "the face (eyes, lips, nose) mean the fit missed there; ears and the neck cut matter less."),
    ("model/preview.png", "model preview",
     "The anatomy inside a cut-away skin: check that bones, eyes, teeth and muscles sit where "
     "they belong and that nothing pokes through the skin."),
)
LOW_LANDMARK_CONFIDENCE = 0.5
_LIST_SHOWN = 12     # items of a list shown before "... n more"
_TABLE_DEPTH = 3     # nesting shown as tables; deeper goes to <pre> JSON
_INLINE = 8          # a nested dict of at most this many scalars is one line
_OPEN_LEAVES = 24    # a detail section with at most this many values starts open
_E = html.escape     # quote=True: safe in text and in attribute values


def find_warnings(report: Any) -> list[tuple[str, str]]:
    """``(section, text)`` for every entry of every ``warnings`` list (or ``{name: reason}``
    dict) anywhere in the report, so none hides in a collapsed section."""
    found: list[tuple[str, str]] = []

    def walk(obj, path):
        if isinstance(obj, Mapping):
            for k, v in obj.items():
                if k == "warnings":
                    where = ".".join(path) or "report"
                    if isinstance(v, Mapping):
                        found.extend((where, f"{k2}: {v2}") for k2, v2 in v.items())
                    elif isinstance(v, (list, tuple)):
                        found.extend((where, w if isinstance(w, str) else _json(w)) for w in v)
                    elif v:
                        found.append((where, str(v)))
                else:
                    walk(v, path + [str(k)])
        elif isinstance(obj, (list, tuple)):
            for i, v in enumerate(obj):
                walk(v, path + [str(i)])

    walk(report, [])
    return found


def _json(v) -> str:
    return json.dumps(v, default=str, ensure_ascii=False)


def _num(v) -> str:
    if isinstance(v, bool) or v is None:
        return {True: "yes", False: "no", None: "—"}[v]
    if isinstance(v, float):
        return f"{v:.4g}" if math.isfinite(v) else str(v)
    return str(v)


def _code(text: str) -> str:
    """Escaped ``text`` with its `backticked` parts as <code>."""
    return "".join(f"<code>{_E(p)}</code>" if i % 2 else _E(p) for i, p in enumerate(text.split("`")))


def _scalar(v) -> bool:
    return not isinstance(v, (Mapping, list, tuple))


def _leaves(v) -> int:
    if isinstance(v, Mapping):
        return sum(_leaves(x) for x in v.values())
    if isinstance(v, (list, tuple)):
        return sum(_leaves(x) for x in v[:_LIST_SHOWN])
    return 1


def _get(obj, *keys):
    for k in keys:
        if not isinstance(obj, Mapping):
            return None
        obj = obj.get(k)
    return obj


def _truncated(v, depth=0):
    """``v`` with long lists cut (for the <pre> JSON of deep values)."""
    if isinstance(v, Mapping):
        return {str(k): _truncated(x, depth + 1) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        head = [_truncated(x, depth + 1) for x in v[:_LIST_SHOWN]]
        return head + ([f"... {len(v) - _LIST_SHOWN} more"] if len(v) > _LIST_SHOWN else [])
    return v


def _value(v, depth=0) -> str:
    """Readable HTML of a report value: scalars as text, dicts as nested tables, long lists
    cut, anything deeper as pretty JSON."""
    if isinstance(v, Mapping):
        if not v:
            return "<span class='dim'>(none)</span>"
        if depth >= 1 and len(v) <= _INLINE and all(_scalar(x) for x in v.values()):
            return " · ".join(f"{_E(str(k))} <b>{_E(_num(x))}</b>" for k, x in v.items())
        if depth >= _TABLE_DEPTH:
            return f"<pre>{_E(json.dumps(_truncated(v), indent=1, default=str, ensure_ascii=False))}</pre>"
        rows = "".join(f"<tr><th>{_E(str(k))}</th><td>{_value(x, depth + 1)}</td></tr>" for k, x in v.items())
        return f"<table class='kv'>{rows}</table>"
    if isinstance(v, (list, tuple)):
        if not v:
            return "<span class='dim'>(none)</span>"
        more = (f" <span class='dim'>… {len(v) - _LIST_SHOWN} more ({len(v)} in all)</span>"
                if len(v) > _LIST_SHOWN else "")
        head = v[:_LIST_SHOWN]
        if all(_scalar(x) for x in head):
            return _E(", ".join(_num(x) for x in head)) + more
        if depth >= _TABLE_DEPTH:
            return f"<pre>{_E(json.dumps(_truncated(v), indent=1, default=str, ensure_ascii=False))}</pre>"
        return "<ol class='items'>" + "".join(f"<li>{_value(x, depth + 1)}</li>" for x in head) + "</ol>" + more
    return _E(_num(v))


def _key_figures(report: Mapping[str, Any]) -> list[tuple[str, str, bool]]:
    """``(label, value HTML, flagged)`` of the figures a person reads first; any that the
    report lacks are left out."""
    out: list[tuple[str, str, bool]] = []
    oc = _get(report, "orientation", "confidence")
    if oc is not None:
        out.append(("orientation confidence", _E(_num(oc)), False))
    an = report.get("analysis")
    if isinstance(an, Mapping):
        c, t = an.get("confidence"), an.get("threshold")
        low = isinstance(c, (int, float)) and isinstance(t, (int, float)) and c < t
        out.append(("analysis confidence", f"{_E(_num(c))} <span class='dim'>(threshold {_E(_num(t))})</span>",
                    bool(an.get("needs_review")) or low))
        if an.get("parts"):
            out.append(("analysis parts", _value(an["parts"], _TABLE_DEPTH - 1), False))
    lc = report.get("landmark_confidence")
    if isinstance(lc, Mapping) and lc:
        low = {k: v for k, v in lc.items() if isinstance(v, (int, float)) and v < LOW_LANDMARK_CONFIDENCE}
        text = (", ".join(f"{_E(str(k))} {_E(_num(v))}" for k, v in sorted(low.items(), key=lambda kv: kv[1]))
                if low else f"none of {len(lc)}")
        out.append((f"landmarks below {LOW_LANDMARK_CONFIDENCE:g} confidence", text, bool(low)))
    for sec, qkey, label in (("remesh", "quality", "remeshed tets"), ("volume_morph", "tets_after", "morphed tets")):
        q = _get(report, sec, qkey)
        if isinstance(q, Mapping):
            inv, mind = q.get("n_inverted"), _get(q, "min_dihedral_deg", "min")
            bad = isinstance(inv, (int, float)) and inv > 0
            out.append((label, f"{_E(_num(inv))} inverted of {_E(_num(q.get('n_tets')))}, "
                               f"min dihedral {_E(_num(mind))}°", bad))
            break  # the remesh's tets are the model's; the volume morph's only without it
    ed = report.get("edited")
    if isinstance(ed, Mapping) and ed:
        out.append(("edited by hand", _value(ed, _TABLE_DEPTH - 1), False))
    if report.get("edit_notes"):
        out.append(("edit notes", _value(report["edit_notes"], _TABLE_DEPTH - 1), False))
    return out


_CSS = """body{font-family:sans-serif;margin:1.5em 2em;max-width:1150px;color:#222}
h1{margin-bottom:.2em}h2{margin-top:1.4em;border-bottom:1px solid #ddd}
table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:2px 8px;vertical-align:top;text-align:left}
th{font-weight:normal;background:#f6f6f6}table.kv table.kv{font-size:92%}
.review{background:#b00;color:#fff;padding:.8em 1em;margin:.6em 0;font-size:130%;font-weight:bold;border-radius:4px}
.review span{font-weight:normal;font-size:80%}
.warnings{background:#fff4d6;border:2px solid #e0a000;padding:.5em 1em;border-radius:4px}
.warnings h2{margin:.2em 0;border:0}.warnings li{margin:.2em 0}.where{color:#850;font-family:monospace}
.ok{background:#eef8ee;border:1px solid #8c8;padding:.4em 1em;border-radius:4px}
figure{margin:1em 0 2em}figure img{max-width:100%;max-height:640px;border:1px solid #ccc}
figcaption{margin-top:.3em}figcaption b{display:block}
.flag td{background:#fde2e2}.dim{color:#888}.ran{color:#a60}.reused{color:#06a}
pre{margin:0;max-height:24em;overflow:auto;font-size:85%}ol.items{margin:0;padding-left:1.5em}
details{margin:.6em 0}summary{cursor:pointer;font-size:115%;font-weight:bold}"""


def report_html(report: Mapping[str, Any], files: Iterable[str] = ()) -> str:
    """A self-contained page (no external CSS / JS; pictures by relative path, so the folder
    can be moved): the needs-review banner and every warning first, then the pictures that
    were published (``files``: their names), the key figures, the steps and every other
    section. Everything from the report is escaped; missing sections are left out."""
    files = set(files)
    name, inp = str(report.get("name", "")), str(report.get("input", ""))
    parts = [f"<h1>anatomorph — {_E(name)}</h1>", f"<p>input: <code>{_E(inp)}</code></p>"]

    an = report.get("analysis")
    if isinstance(an, Mapping) and an.get("needs_review"):
        parts.append(f"<div class='review' id='needs-review'>NEEDS REVIEW <span>analysis confidence "
                     f"{_E(_num(an.get('confidence')))}, threshold {_E(_num(an.get('threshold')))}: "
                     "check the pictures below before using the model</span></div>")
    warns = find_warnings(report)
    if warns:
        items = "".join(f"<li><span class='where'>{_E(w)}</span>: {_E(t)}</li>" for w, t in warns)
        parts.append(f"<div class='warnings' id='warnings'><h2>warnings ({len(warns)})</h2><ul>{items}</ul></div>")
    else:
        parts.append("<p class='ok' id='warnings'>no warnings</p>")

    pics = [(f, title, what) for f, title, what in PICTURES if f in files]
    if pics:
        figs = "".join(
            f"<figure><a href='{_E(quote(f))}'><img src='{_E(quote(f))}' alt='{_E(title)}'></a>"
            f"<figcaption><b>{_E(title)}</b> <span class='dim'>{_E(f)}</span><br>{_code(what)}</figcaption></figure>"
            for f, title, what in pics)
        parts.append(f"<h2 id='pictures'>pictures</h2>{figs}")

    keys = _key_figures(report)
    if keys:
        rows = "".join(f"<tr{' class=flag' if bad else ''}><th>{_E(k)}</th><td>{v}</td></tr>" for k, v, bad in keys)
        parts.append(f"<h2 id='figures'>key figures</h2><table>{rows}</table>")

    steps = [s for s in report.get("steps", []) or [] if isinstance(s, Mapping)]
    if steps:
        rows = "".join(
            f"<tr><td>{_E(str(s.get('step', '')))}</td><td class='{_E(str(s.get('status', '')))}'>"
            f"{_E(str(s.get('status', '')))}</td><td>{_E(_num(s.get('seconds')))}</td>"
            f"<td>{_E(str(s.get('why') or ''))}</td></tr>" for s in steps)
        total = (f" <span class='dim'>({_E(_num(report['seconds']))} s in all)</span>"
                 if report.get("seconds") is not None else "")
        parts.append(f"<h2 id='steps'>steps{total}</h2><table><tr><th>step</th><th>status</th>"
                     f"<th>seconds</th><th>why</th></tr>{rows}</table>")

    shown = {"name", "input", "steps", "seconds", "edited", "edit_notes"}
    rest = [(k, v) for k, v in report.items() if k not in shown]
    flat = {k: v for k, v in rest if _scalar(v)}
    rest = [(k, v) for k, v in rest if not _scalar(v)]
    if rest or flat:
        parts.append("<h2 id='sections'>details</h2>")
        if flat:
            parts.append(_value(flat))
        for k, v in rest:
            small = _leaves(v) <= _OPEN_LEAVES
            parts.append(f"<details{' open' if small else ''}><summary>{_E(str(k))}</summary>{_value(v)}</details>")
    if files:
        links = "".join(f"<li><a href='{_E(quote(f))}'>{_E(f)}</a></li>" for f in sorted(files))
        parts.append(f"<details><summary>files ({len(files)})</summary><ul>{links}</ul></details>")

    body = "\n".join(parts)
    return (f"<!doctype html><html><head><meta charset='utf-8'><title>anatomorph: {_E(name)}</title>"
            f"<style>{_CSS}</style></head><body>\n{body}\n</body></html>\n")
