"""The template DAG's steps (flows/build_template.py): built once, shared by every target."""
