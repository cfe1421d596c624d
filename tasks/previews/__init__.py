"""Pictures for people, outside every computation's cache key.

Each picture a run publishes is drawn by a step of its own defined here
(``curves_preview``, ``surface_preview``, ``analysis_preview``, ``model_preview``,
``simulate_preview``, ``preset_sheet``, ``rig_preview``) from the artifacts of the step it
shows. No computing step imports these modules, so editing a plot re-runs only the picture
steps (their keys cover this folder); ``tests/test_code_health.py`` checks it. The other
modules draw the template's parts, generated heads and landmarks for the CLI's
``template preview``, bench scripts and visual checks."""
