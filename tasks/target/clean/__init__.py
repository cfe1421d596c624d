"""Step 2 (§4): clean the target mesh and build its shrink-wrapped level set."""
