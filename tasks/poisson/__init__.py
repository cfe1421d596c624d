"""Poisson systems of §7/§8 as *precompute once, solve per target* numerical cores.

- :mod:`tasks.poisson.surface` — finite-volume area-weighted surface Laplacian (§8)
- :mod:`tasks.poisson.grid3d` — 3D grid Poisson with Dirichlet at the skin (§8 end)
- :mod:`tasks.poisson.image2d` — 2D image Poisson with Dirichlet at polylines (§7)

Every ``build_*`` returns a system object holding the matrices and the factorization;
``system.to_arrays()`` gives ``{name: numpy array}`` for the artifact store and
``<System>.from_arrays(d)`` restores it without refactorizing (for the direct solver).
"""
