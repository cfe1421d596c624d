"""Tiny synthetic shapes shared by the remesh / collisions / export / ears tests."""

from __future__ import annotations

import numpy as np


def tet_block(n: int = 3, size: float = 0.04):
    """A cube of ``n^3`` cells, each split into 6 positively oriented tets (Kuhn)."""
    g = np.linspace(-size / 2, size / 2, n + 1)
    X, Y, Z = np.meshgrid(g, g, g, indexing="ij")
    V = np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1)
    idx = np.arange((n + 1) ** 3).reshape(n + 1, n + 1, n + 1)
    perms = [(0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)]
    T = []
    for i in range(n):
        for j in range(n):
            for k in range(n):
                for p in perms:
                    c = np.array([i, j, k])
                    pts = [c.copy()]
                    for ax in p:
                        c = c.copy()
                        c[ax] += 1
                        pts.append(c)
                    T.append([idx[tuple(q)] for q in pts])
    T = np.array(T, np.int64)
    d = V[T[:, 1:]] - V[T[:, :1]]
    neg = np.einsum("ij,ij->i", d[:, 0], np.cross(d[:, 1], d[:, 2])) < 0
    T[neg] = T[neg][:, [0, 2, 1, 3]]
    return V, T


def ellipsoid(radii=(0.1, 0.12, 0.08), subdiv: int = 3, centre=(0.0, 0.0, 0.0)):
    """Closed outward triangle mesh of an ellipsoid."""
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=subdiv)
    V = np.asarray(s.vertices) * np.asarray(radii) + np.asarray(centre)
    return V, np.asarray(s.faces, np.int64)


def sphere(r=0.04, subdiv: int = 2, centre=(0.0, 0.0, 0.0)):
    return ellipsoid((r, r, r), subdiv, centre)


def similarity(angle=0.7, axis=(1.0, 2.0, 0.5), scale=10.0, t=(1.0, -2.0, 3.0), mirror=False):
    """A 4x4 similarity ``x -> s R x + t`` (R a rotation; ``mirror``: times diag(1,1,-1))."""
    from scipy.spatial.transform import Rotation

    a = np.asarray(axis, float)
    R = Rotation.from_rotvec(angle * a / np.linalg.norm(a)).as_matrix()
    if mirror:
        R = R @ np.diag([1.0, 1.0, -1.0])
    T = np.eye(4)
    T[:3, :3] = scale * R
    T[:3, 3] = t
    return T


def voxel_surface(occ, xs, ys, zs):
    """Closed outward surface of the occupied cells ``occ (nx, ny, nz)`` of the rectilinear
    grid with node coordinates ``xs (nx+1,)``, ``ys``, ``zs``; two triangles per face."""
    occ = np.pad(np.asarray(occ, bool), 1)
    xs, ys, zs = (np.concatenate([[c[0] - 1.0], c, [c[-1] + 1.0]]) for c in (xs, ys, zs))
    nn = np.array([len(xs), len(ys), len(zs)])
    quads = []
    for ax in range(3):
        a = np.take(occ, range(occ.shape[ax] - 1), axis=ax)
        b = np.take(occ, range(1, occ.shape[ax]), axis=ax)
        for sgn, m in ((1, a & ~b), (-1, ~a & b)):   # normal +ax (a occupied) / -ax
            for c in np.argwhere(m):
                c = c.copy()
                c[ax] += 1                     # the node plane between the two cells
                u, v = [d for d in range(3) if d != ax]
                corners = []
                for du, dv in ((0, 0), (1, 0), (1, 1), (0, 1)):
                    q = c.copy()
                    q[u] += du
                    q[v] += dv
                    corners.append(np.ravel_multi_index(q, nn))
                # (u, v, ax) right-handed when ax follows v cyclically
                rh = (v - u) % 3 == 1
                if (sgn > 0) != rh:
                    corners = corners[::-1]
                quads.append(corners)
    Q = np.array(quads, np.int64)
    F = np.vstack([Q[:, [0, 1, 2]], Q[:, [0, 2, 3]]])
    used, inv = np.unique(F.ravel(), return_inverse=True)
    I, J, K = np.unravel_index(used, nn)
    V = np.stack([xs[I], ys[J], zs[K]], 1)
    return V, inv.reshape(F.shape).astype(np.int64)


def slit_grid(gap: float, h: float, n):
    """Grid lines ``(xs, ys, zs)`` of an ``n`` cell box of cell size ``h`` whose middle y row
    is a slit ``gap`` thick at y = 0."""
    nx, ny, nz = n
    xs = np.linspace(-nx * h / 2, nx * h / 2, nx + 1)
    yl = np.linspace(-ny * h / 2, -gap / 2, ny // 2 + 1)
    ys = np.concatenate([yl, -yl[::-1]])
    zs = np.linspace(-nz * h / 2, nz * h / 2, nz + 1)
    return xs, ys, zs


def slit_head(gap: float = 4e-4, h: float = 0.008, n=(8, 8, 6)):
    """A box "head" (about 64 x 64 x 48 mm) with a closed "mouth": a slit ``gap`` thick at
    y = 0 from the front face (x max) to the middle. Returns ``(V, F)`` and the slit's
    x range."""
    nx, ny, nz = n
    xs, ys, zs = slit_grid(gap, h, n)
    occ = np.ones((nx, len(ys) - 1, nz), bool)
    occ[nx // 2:, ny // 2, :] = False            # the slit cells (y in [-gap/2, gap/2])
    occ[nx // 2:, ny // 2, 0] = True             # closed at the sides (z ends): a pocket
    occ[nx // 2:, ny // 2, -1] = True
    return voxel_surface(occ, xs, ys, zs), (0.0, xs[-1])


def grid_tets(occ, xs, ys, zs):
    """Conforming Kuhn tets (6 per cell, positive) of the occupied cells of a rectilinear
    grid; nodes are the grid nodes (unused ones dropped). Returns ``(TV, TT)``."""
    occ = np.asarray(occ, bool)
    nn = (len(xs), len(ys), len(zs))
    perms = [(0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)]
    cells = np.argwhere(occ)
    T = []
    for p in perms:
        c = cells.copy()
        pts = [c.copy()]
        for ax in p:
            c = c.copy()
            c[:, ax] += 1
            pts.append(c)
        T.append(np.stack([np.ravel_multi_index(q.T, nn) for q in pts], 1))
    T = np.vstack(T)
    used, inv = np.unique(T.ravel(), return_inverse=True)
    I, J, K = np.unravel_index(used, nn)
    V = np.stack([np.asarray(xs)[I], np.asarray(ys)[J], np.asarray(zs)[K]], 1)
    T = inv.reshape(T.shape).astype(np.int64)
    d = V[T[:, 1:]] - V[T[:, :1]]
    neg = np.einsum("ij,ij->i", d[:, 0], np.cross(d[:, 1], d[:, 2])) < 0
    T[neg] = T[neg][:, [0, 2, 1, 3]]
    return V, T


def slit_model(gap: float = 1e-3, h: float = 0.008, n=(8, 8, 6)):
    """The :func:`slit_head` box with a cranium block above the slit and a jaw block below
    it (bones as removed cells), and its conforming Kuhn flesh tets. Returns a dict: skin,
    cranium, jaw ``(V, F)``; ``TV``, ``TT``; ``cranium_nodes``, ``jaw_nodes``; ``joint``
    (point, axis); ``slit`` sample points in the slit's mid-plane."""
    nx, ny, nz = n
    xs = np.linspace(-nx * h / 2, nx * h / 2, nx + 1)
    yl = np.linspace(-ny * h / 2, -gap / 2, ny // 2 + 1)
    ys = np.concatenate([yl, -yl[::-1]])
    zs = np.linspace(-nz * h / 2, nz * h / 2, nz + 1)
    my = ny // 2                                  # the slit row of cells
    body = np.ones((nx, len(ys) - 1, nz), bool)
    body[nx // 2:, my, 1:-1] = False
    cran = np.zeros_like(body)
    cran[2:nx - 3, my + 2:my + 4, 2:nz - 2] = True
    jaw = np.zeros_like(body)
    jaw[3:nx - 2, my - 3:my - 1, 2:nz - 2] = True
    flesh = body & ~cran & ~jaw
    TV, TT = grid_tets(flesh, xs, ys, zs)
    skin = voxel_surface(body, xs, ys, zs)
    CR = voxel_surface(cran, xs, ys, zs)
    JW = voxel_surface(jaw, xs, ys, zs)
    from scipy.spatial import cKDTree

    tree = cKDTree(TV)
    cn = np.unique(tree.query(CR[0])[1])
    jn = np.unique(tree.query(JW[0])[1])
    g = np.stack(np.meshgrid(np.linspace(0.15, 0.9, 10) * xs[-1], [0.0],
                             np.linspace(-0.6, 0.6, 9) * zs[-1], indexing="ij"), -1).reshape(-1, 3)
    return {"skin": skin, "cranium": CR, "jaw": JW, "TV": TV, "TT": TT, "cranium_nodes": cn,
            "jaw_nodes": jn, "joint": (np.array([xs[1], 0.0, 0.0]), np.array([0.0, 0.0, 1.0])),
            "slit": g, "gap": gap}
