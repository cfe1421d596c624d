"""Pinned template sources (wheels from the package registry); see :mod:`tasks.sources.core`."""
