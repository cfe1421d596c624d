"""Fixed-size stencil curvature (§6, Figs. 4-5); see :mod:`tasks.target.curvature.core`."""
