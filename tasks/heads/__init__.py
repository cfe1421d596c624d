"""Varied test heads from MakeHuman HM08 (parsing in hm08.py, generator in core.py)."""
