"""Step 1: read a target head mesh and validate it."""
