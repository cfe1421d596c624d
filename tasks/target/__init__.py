"""The per-target DAG's steps (flows/build_model.py): one scan in, one model out."""
