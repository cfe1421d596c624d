"""Simulation flow (DESIGN.md "Simulation"): quasistatic flesh with active
muscles on a model's tets, cranium fixed, jaw rotating about its joint axis; named
presets from ``templates/presets/``. Wiring only.

For the CLI (``anatomorph simulate OUT/<name> --preset smile``) call
:func:`simulate_model`::

    from anatomorph.flows.simulate import simulate_model
    refs = simulate_model(store, model_refs, "smile")               # a preset
    refs = simulate_model(store, model_refs, None, activations={"zygomaticus_major": 1.0},
                          jaw_deg=5.0)                              # own activations
    refs = simulate_model(store, model_refs, "all")                 # every preset + sheet

``model_refs`` is a dict of Refs with the template flow's names: ``tets_npz``,
``muscles``, ``skin``, ``joint`` (``flows.build_template.template_steps`` returns all of
them); a per-target model passes its morphed ones under the same names, plus optionally
``embed`` / ``embed_report`` (else they are computed by ``template_embed``) and
``cap_skin`` (the template skin, whose ``is_cap`` field marks the neck cap, for tets
without their own ``skin_on_cap``: a target's remeshed flesh) and ``parts`` (the
model's eyeballs, which the flesh is kept out of); ``to_target`` is a
parameter (4x4 canonical -> target similarity) for outputs in the target's frame.

A target (``anatomorph simulate OUT/<name>``, :func:`flows.cli.cmd_simulate`) is
simulated on its exported flesh, the remeshed tets (``model_tets`` of
:func:`flows.build_model.model_steps`, the mesh of ``model/flesh.vtu``), with its
morphed muscles (``model_muscles``), morphed skin (``surface_canonical``) and joint
(``model_joint``); the muscle embedding of those tets is computed here by
``template_embed`` (cached per model, a few seconds).

:func:`simulate_model` returns ``{"skin", "tets", "report", "preview"}`` Refs for one
preset (``skin`` PLY in template vertex order, ``tets`` VTU, ``report`` JSON: the
``simulate`` step's; ``preview`` PNG: the ``simulate_preview`` step's, drawn from them),
or for ``"all"``: ``{preset: {...}, "sheet": Ref}`` (``sheet``: the ``preset_sheet``
step's). :func:`export_simulation` writes
them into an output folder (``skin.ply``, ``tets.vtu``, ``report.json``,
``preview.png``; ``"all"``: a sub-folder per preset and ``sheet.png``).

The blendshape rig (``anatomorph simulate OUT/<name> --rig``, :mod:`flows.rig`) makes one
:func:`simulate_one` call per target, the same call a preset makes here (the rig draws
no per-target preview: it publishes none).

Errors the user can fix (unknown preset or muscle, activation outside [0, 1], bad
activation file via :func:`tasks.simulation.simulate.task.load_activations_file`) raise
``InputError`` with a one-line message.
"""

from __future__ import annotations

from typing import Any, Mapping

from prefect import flow

from anatomorph.tasks.store import Ref, Store
from anatomorph.tasks.previews.simulate import preset_sheet, simulate_preview
from anatomorph.tasks.simulation.simulate.task import list_presets, load_preset, simulate
from anatomorph.tasks.template.embed.task import template_embed

SIMULATE_STEPS = (template_embed, simulate, simulate_preview, preset_sheet)


def embedding(refs: Mapping[str, Ref], params: Mapping[str, Mapping[str, Any]] | None = None) -> dict:
    """``{"embed", "embed_report"}`` of a model (computed, or passed through)."""
    if "embed" in refs and "embed_report" in refs:
        return {"embed": refs["embed"], "embed_report": refs["embed_report"]}
    e = template_embed(tets_npz=refs["tets_npz"], muscles=refs["muscles"], skin=refs["skin"],
                       **dict((params or {}).get("template_embed", {})))
    return {"embed": e["embed"], "embed_report": e["report"]}


def simulate_one(refs: Mapping[str, Ref], emb: Mapping[str, Ref], label: str, activations: dict,
                 jaw_deg: float, params: Mapping[str, Mapping[str, Any]] | None = None) -> dict:
    """One ``simulate`` step: the model ``refs`` with its embedding ``emb``
    (:func:`embedding`) under ``activations`` and ``jaw_deg``. Every caller (a preset,
    ``all``, the rig) goes through here, so the same label and load are the same
    cached step."""
    sp = dict((params or {}).get("simulate", {}))
    return simulate(tets_npz=refs["tets_npz"], embed=emb["embed"], embed_report=emb["embed_report"],
                    joint=refs["joint"], skin=refs["skin"], muscles=refs.get("muscles"),
                    cap_skin=refs.get("cap_skin"), parts=refs.get("parts"), activations=activations,
                    jaw_deg=float(jaw_deg), label=label, **sp)


def simulate_steps(refs: Mapping[str, Ref], preset: str | None, *, activations: dict | None = None,
                   jaw_deg: float | None = None,
                   params: Mapping[str, Mapping[str, Any]] | None = None) -> dict:
    params = params or {}
    emb = embedding(refs, params)
    sp = dict(params.get("simulate", {}))

    def one(name, acts, jaw):
        out = simulate_one(refs, emb, name, acts, jaw, params)
        pv = simulate_preview(skin=out["skin"], rest=refs["skin"], report=out["report"],
                              to_target=sp.get("to_target"))
        return dict(out, preview=pv["preview"])

    if preset == "all":
        out = {}
        for name in list_presets():
            p = load_preset(name)
            out[name] = one(name, p["activations"], p["jaw_deg"])
        rest = refs["skin"] if "to_target" not in sp else out["neutral"]["skin"]
        out["sheet"] = preset_sheet(skins={n: out[n]["skin"] for n in list_presets()}, rest=rest,
                                    order=list_presets(), title="anatomorph presets",
                                    to_target=sp.get("to_target"))["sheet"]
        return out
    p = load_preset(preset) if preset else {"activations": {}, "jaw_deg": 0.0}
    acts = dict(p["activations"])
    if isinstance(activations, Mapping) and isinstance(activations.get("activations"), Mapping):
        # the file form {"activations": {...}, "jaw_deg": x}
        if jaw_deg is None and "jaw_deg" in activations:
            jaw_deg = float(activations["jaw_deg"])
        activations = activations["activations"]
    if activations is not None:
        acts = dict(activations)  # an activation file replaces the preset's muscles
    jaw = p["jaw_deg"] if jaw_deg is None else float(jaw_deg)
    return one(preset or "custom", acts, jaw)


@flow(name="simulate", log_prints=False, validate_parameters=False)
def simulate_flow(refs: dict, preset: str | None, activations: dict | None = None,
                  jaw_deg: float | None = None, params: dict | None = None) -> dict:
    return simulate_steps(refs, preset, activations=activations, jaw_deg=jaw_deg, params=params)


def template_refs(store: Store, params: Mapping[str, Mapping[str, Any]] | None = None, *,
                  mode: str = "resolve") -> dict:
    """The template Refs the simulation needs (``tets_npz``, ``muscles``, ``skin``,
    ``joint``, ``mirror``, ``landmarks``), from only the template steps that make them
    (``mode="resolve"``: from the cache, never computed)."""
    from anatomorph.tasks.steps import run_context
    from anatomorph.tasks.sources.task import pin_params, sources
    from anatomorph.tasks.template.bones.task import template_bones
    from anatomorph.tasks.template.muscles.task import template_muscles
    from anatomorph.tasks.template.skin.task import template_skin
    from anatomorph.tasks.template.tets.task import template_tets

    p = {k: dict(v) for k, v in (params or {}).items()}
    with run_context(store, "template", mode=mode):
        anny = sources(**pin_params("anny"))["manifest"]
        myo = sources(**pin_params("myo-sim"))["manifest"]
        skin = template_skin(sources=anny, **p.get("template_skin", {}))
        bones = template_bones(skin=skin["skin"], landmarks=skin["landmarks"], parts=skin["parts"],
                               sources={"anny": anny, "myo-sim": myo}, **p.get("template_bones", {}))
        mus = template_muscles(skin=bones["skin"], landmarks=skin["landmarks"], cranium=bones["cranium"],
                               jaw=bones["jaw"], **p.get("template_muscles", {}))
        tets = template_tets(skin=bones["skin"], cranium=bones["cranium"], jaw=bones["jaw"],
                             **p.get("template_tets", {}))
    return {"tets_npz": tets["tets_npz"], "muscles": mus["muscles"], "skin": bones["skin"],
            "joint": bones["joint"], "mirror": skin["mirror"], "landmarks": skin["landmarks"]}


def simulate_model(store: Store, refs: Mapping[str, Ref], preset: str | None = "neutral", *,
                   activations: dict | None = None, jaw_deg: float | None = None,
                   params: Mapping[str, Mapping[str, Any]] | None = None,
                   mode: str = "direct") -> dict:
    """Run one preset (or ``"all"``) on a model outside any Prefect flow (``mode`` as in
    :func:`tasks.steps.run_context`); returns the Refs described in the module docstring."""
    from anatomorph.tasks.steps import run_context

    with run_context(store, "simulate", mode=mode):
        return simulate_steps(refs, preset, activations=activations, jaw_deg=jaw_deg, params=params)


#: file names of a simulation's outputs in an output folder
FILES = {"skin": "skin.ply", "tets": "tets.vtu", "report": "report.json", "preview": "preview.png"}


def export_simulation(store: Store, refs: Mapping, out_dir) -> list:
    """Copy a :func:`simulate_model` result into ``out_dir``: ``skin.ply``, ``tets.vtu``,
    ``report.json``, ``preview.png`` (for ``"all"``: one sub-folder per preset and
    ``sheet.png``). Returns the written paths."""
    from pathlib import Path

    from anatomorph.tasks.store import atomic_write_bytes

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for k, v in refs.items():
        if isinstance(v, Mapping):
            written += export_simulation(store, v, out / k)
        elif k in FILES or k == "sheet":
            p = out / FILES.get(k, "sheet.png")
            atomic_write_bytes(p, store.get_bytes(v))
            written.append(p)
    return written
