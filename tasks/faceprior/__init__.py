"""Learned face prior used through renders (BlazeFace + Face Mesh on CPU renders of a mesh)."""
