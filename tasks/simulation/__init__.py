"""The simulation's steps (flows/simulate.py): a model driven by muscle activations."""
