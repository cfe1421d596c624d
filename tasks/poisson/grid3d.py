"""§8 (end): 3D grid Poisson ``∇²u = 0`` with Dirichlet conditions at the template skin.

Precompute once (template): a regular grid over the skin's bounding box; every
7-point-stencil arm that crosses the skin (a closed triangle mesh) gets a Gibou et al.
(2002) Dirichlet condition at the crossing, whose value is interpolated barycentrically
from the crossed triangle's vertex displacements. Per target only the skin displacements
``U (n_skin, 3)`` change: ``field = solve(system, U)`` then ``interpolate(system, field, P)``
moves flesh tet nodes, eyes, teeth and bone vertices (trilinear).

Unknowns
--------
Only the grid nodes **inside** the skin are unknowns: with Gibou's treatment every arm
between an inside and an outside node is cut, so the inside nodes form a closed system
(the outside field never enters the inside solution). The nodes of a one-cell band
**outside** the skin (plus the corners of cells holding a skin vertex) get values by a
weighted least-squares *linear* fit to the nearest inside nodes and skin-crossing values
(a ghost-value extension), so that trilinear interpolation at points near the skin is
exact for linear displacements and second order for smooth ones. Solving the outside
region too would need a box boundary condition and ~3× more unknowns, and Neumann-type
outer conditions would spoil linear exactness at the skin.

Crossing detection is vectorised: for each axis every grid line parallel to it is tested
against every triangle whose projection covers it (a rasterisation of the projected
triangles onto the grid lines, with a half-open edge rule so that a line through a shared
edge or vertex is counted once). Inside/outside is the crossing parity along the lines
(majority of the three axes). The grid origin is offset by a non-round fraction of the
spacing so that the mirror plane of a symmetric template does not hold grid lines.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.ndimage import binary_dilation

from tasks.errors import MeshError
from tasks.poisson import _grid
from tasks.poisson._linsolve import SPDSolver, csr_from_arrays, csr_to_arrays

ORIGIN_OFFSET = 0.2718281828  # fraction of a cell the grid is shifted by


@dataclass
class GridSystem:
    """Precomputed 3D grid Poisson system (see module docstring).

    origin : (3,) float64, h : float, shape : (3,) int64
    vid : (nx*ny*nz,) int64 — row of each grid node in a field (-1: no value)
    n_inside : number of unknown (inside) nodes; field rows ``[:n_inside]``
    solver : SPDSolver on ``K (n_inside, n_inside)``
    R : (n_inside, n_skin) csr — right-hand side ``K u = R U``
    Eu : (n_band, n_inside) csr, Eg : (n_band, n_skin) csr — band values ``Eu u + Eg U``
    n_crossings, n_dropped : diagnostics (crossings found; inconsistent arms, 0 if watertight)
    """

    origin: np.ndarray
    h: float
    shape: np.ndarray
    vid: np.ndarray
    n_inside: int
    solver: SPDSolver
    R: sp.csr_matrix
    Eu: sp.csr_matrix
    Eg: sp.csr_matrix
    n_crossings: int = 0
    n_dropped: int = 0

    @property
    def n_skin(self) -> int:
        return self.R.shape[1]

    @property
    def n_values(self) -> int:
        return self.n_inside + self.Eu.shape[0]

    def node_positions(self) -> np.ndarray:
        """``(n_values, 3)`` positions of the field rows."""
        nodes = np.flatnonzero(self.vid >= 0)
        rows = self.vid[nodes]
        P = np.empty((self.n_values, 3))
        P[rows] = np.stack(np.unravel_index(nodes, tuple(self.shape)), 1) * self.h + self.origin
        return P

    def to_arrays(self) -> dict:
        d = {"origin": np.asarray(self.origin, np.float64), "h": np.array(float(self.h)),
             "shape": np.asarray(self.shape, np.int64), "vid": np.asarray(self.vid, np.int64),
             "n_inside": np.array(self.n_inside, np.int64),
             "diag": np.array([self.n_crossings, self.n_dropped], np.int64)}
        d.update(self.solver.to_arrays("K"))
        d.update(csr_to_arrays(self.R, "R"))
        d.update(csr_to_arrays(self.Eu, "Eu"))
        d.update(csr_to_arrays(self.Eg, "Eg"))
        return d

    @classmethod
    def from_arrays(cls, d: dict) -> "GridSystem":
        return cls(origin=np.asarray(d["origin"]), h=float(d["h"]), shape=np.asarray(d["shape"]),
                   vid=np.asarray(d["vid"]), n_inside=int(d["n_inside"]),
                   solver=SPDSolver.from_arrays(d, "K"), R=csr_from_arrays(d, "R"),
                   Eu=csr_from_arrays(d, "Eu"), Eg=csr_from_arrays(d, "Eg"),
                   n_crossings=int(d["diag"][0]), n_dropped=int(d["diag"][1]))


def _edge_fn(ay, az, by, bz, py, pz):
    """Twice the signed area of (a, b, p) in the projection plane."""
    return (by - ay) * (pz - az) - (bz - az) * (py - ay)


def _owns_zero(ay, az, by, bz):
    """Half-open rule: a point exactly on edge a->b belongs to this triangle iff True."""
    dy, dz = by - ay, bz - az
    return (dz < 0) | ((dz == 0) & (dy > 0))


def axis_crossings(V: np.ndarray, F: np.ndarray, origin, h: float, shape, ax: int):
    """All crossings of the mesh with the grid lines parallel to axis ``ax``.

    Returns ``(line_p, line_q, x, tri, bary)``: the line's indices along the two other
    axes ``p, q`` (in increasing axis order), the coordinate along ``ax``, the triangle
    and the barycentric coordinates ``(c, 3)`` of the crossing point.
    """
    p, q = [a for a in range(3) if a != ax]
    T = V[F]                                           # (m, 3, 3)
    Y, Z = T[:, :, p], T[:, :, q]
    j0 = np.ceil((Y.min(1) - origin[p]) / h).astype(np.int64)
    j1 = np.floor((Y.max(1) - origin[p]) / h).astype(np.int64)
    k0 = np.ceil((Z.min(1) - origin[q]) / h).astype(np.int64)
    k1 = np.floor((Z.max(1) - origin[q]) / h).astype(np.int64)
    nj = np.maximum(j1 - j0 + 1, 0)
    nk = np.maximum(k1 - k0 + 1, 0)
    cnt = nj * nk
    tri = np.repeat(np.arange(len(F)), cnt)
    if len(tri) == 0:
        e = np.zeros(0, np.int64)
        return e, e, np.zeros(0), e, np.zeros((0, 3))
    loc = np.arange(len(tri)) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    jj = j0[tri] + loc // nk[tri]
    kk = k0[tri] + loc % nk[tri]
    py = origin[p] + jj * h
    pz = origin[q] + kk * h
    y, z = Y[tri], Z[tri]
    # edge functions opposite to each vertex: w0 for edge 1->2, etc.
    w = np.stack([_edge_fn(y[:, 1], z[:, 1], y[:, 2], z[:, 2], py, pz),
                  _edge_fn(y[:, 2], z[:, 2], y[:, 0], z[:, 0], py, pz),
                  _edge_fn(y[:, 0], z[:, 0], y[:, 1], z[:, 1], py, pz)], 1)
    area = w.sum(1)
    sgn = np.sign(area)
    ws = w * sgn[:, None]
    own = np.stack([_owns_zero(y[:, 1], z[:, 1], y[:, 2], z[:, 2]),
                    _owns_zero(y[:, 2], z[:, 2], y[:, 0], z[:, 0]),
                    _owns_zero(y[:, 0], z[:, 0], y[:, 1], z[:, 1])], 1)
    own = np.where(sgn[:, None] > 0, own, ~own)
    inside = (area != 0) & np.all((ws > 0) | ((ws == 0) & own), axis=1)
    tri, jj, kk, w, area = tri[inside], jj[inside], kk[inside], w[inside], area[inside]
    bary = w / area[:, None]
    x = np.einsum("ci,ci->c", bary, T[tri][:, :, ax])
    return jj, kk, x, tri, bary


def build_grid_system(V: np.ndarray, F: np.ndarray, *, spacing: float, margin: int = 2,
                      band: int = 1, method: str = "auto", rtol: float = 1e-10,
                      origin_offset: float = ORIGIN_OFFSET) -> GridSystem:
    """Precompute the 3D grid Poisson system over a closed skin mesh.

    Parameters
    ----------
    V : (n, 3) float64, F : (m, 3) int64 — closed (watertight) skin mesh
    spacing : grid spacing ``h`` (same units as ``V``; 2-3 mm for the template)
    margin : empty cells between the mesh bounding box and the grid border
    band : width in cells of the extension band outside the skin
    method : ``"splu"``, ``"cg-amg"``, ``"cg-ilu"`` or ``"auto"`` (splu below 40k inside
        nodes, else cg-amg when pyamg is installed, else cg-ilu)
    rtol : CG relative residual
    """
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3 or len(F) == 0:
        raise MeshError("grid Poisson needs V (n, 3) and F (m, 3) with at least one face")
    if not np.isfinite(V).all():
        raise MeshError("skin vertices are not all finite")
    if not spacing > 0:
        raise MeshError("grid spacing must be positive")
    h = float(spacing)
    lo, hi = V.min(0), V.max(0)
    origin = lo - (margin + origin_offset) * h
    shape = np.ceil((hi - origin) / h).astype(np.int64) + margin + 1
    N = int(np.prod(shape))
    st = _grid.strides(shape)

    arm_a, axis, s, tri, bary = [], [], [], [], []
    parity = np.zeros(3, dtype=object)
    for ax in range(3):
        p, q = [a for a in range(3) if a != ax]
        jj, kk, x, t, b = axis_crossings(V, F, origin, h, shape, ax)
        fx = (x - origin[ax]) / h
        ii = np.floor(fx).astype(np.int64)
        ijk = np.zeros((len(ii), 3), np.int64)
        ijk[:, ax], ijk[:, p], ijk[:, q] = ii, jj, kk
        arm_a.append(ijk @ st); axis.append(np.full(len(ii), ax)); s.append(fx - ii)
        tri.append(t); bary.append(b)
        c = np.zeros(tuple(shape), np.int64)
        ijk1 = ijk.copy(); ijk1[:, ax] += 1
        np.add.at(c, tuple(ijk1.T), 1)
        parity[ax] = (np.cumsum(c, axis=ax) % 2).astype(bool).ravel()
    inside = (parity[0].astype(int) + parity[1] + parity[2]) >= 2
    arm_a = np.concatenate(arm_a); axis = np.concatenate(axis); s = np.concatenate(s)
    tri = np.concatenate(tri); bary = np.concatenate(bary)
    nc = len(tri)
    if not inside.any():
        raise MeshError("no grid node lies inside the skin; use a finer grid spacing")
    W = sp.csr_matrix((bary.ravel(), (np.repeat(np.arange(nc), 3), F[tri].ravel())),
                      shape=(nc, len(V)))
    K, B, uid, n_dropped = _grid.assemble(shape, inside, arm_a, axis, s, np.arange(nc), nc)
    n_in = int(inside.sum())
    R = (B @ W).tocsr()

    # extension band outside the skin
    ins3 = inside.reshape(tuple(shape))
    bandm = binary_dilation(ins3, structure=np.ones((3, 3, 3), bool), iterations=band)
    vc = np.clip(np.floor((V - origin) / h).astype(np.int64), 0, shape - 2)
    for corner in range(8):
        bits = np.array([(corner >> 2) & 1, (corner >> 1) & 1, corner & 1])
        bandm[tuple((vc + bits).T)] = True
    bandm = bandm.ravel() & ~inside
    band_nodes = np.flatnonzero(bandm)
    pos = lambda nodes: np.stack(np.unravel_index(nodes, tuple(shape)), 1) * h + origin
    in_nodes = np.flatnonzero(inside)
    cross_pts = np.einsum("ci,cij->cj", bary, V[F[tri]])
    E = _grid.ls_extension(pos(band_nodes), np.vstack([pos(in_nodes), cross_pts]), h)
    Eu = E[:, :n_in].tocsr()
    Eg = (E[:, n_in:] @ W).tocsr()
    vid = np.full(N, -1, np.int64)
    vid[in_nodes] = uid[in_nodes]
    vid[band_nodes] = n_in + np.arange(len(band_nodes))

    if method == "auto":
        if n_in < 40000:
            method = "splu"
        else:
            try:
                import pyamg  # noqa: F401
                method = "cg-amg"
            except ImportError:
                method = "cg-ilu"
    solver = SPDSolver(K, method=method, rtol=rtol)
    return GridSystem(origin=origin, h=h, shape=shape, vid=vid, n_inside=n_in, solver=solver,
                      R=R, Eu=Eu, Eg=Eg, n_crossings=nc, n_dropped=n_dropped)


def solve(system: GridSystem, U: np.ndarray) -> np.ndarray:
    """Displacement field at the grid nodes from skin displacements.

    Parameters
    ----------
    U : (n_skin, k) float64 — per-vertex skin displacements (k = 3 for x, y, z)

    Returns
    -------
    field : (n_values, k) float64 — rows as ``system.vid``; inside nodes first
    """
    U = np.asarray(U, np.float64)
    one = U.ndim == 1
    U2 = U[:, None] if one else U
    if U2.shape[0] != system.n_skin or not np.isfinite(U2).all():
        raise MeshError(f"expected finite displacements for {system.n_skin} skin vertices, "
                        f"got shape {U.shape}")
    u_in = system.solver.solve(system.R @ U2)
    u_band = system.Eu @ u_in + system.Eg @ U2
    out = np.vstack([u_in, u_band])
    return out[:, 0] if one else out


def interpolate(system: GridSystem, field: np.ndarray, P: np.ndarray, *,
                outside: str = "nan") -> np.ndarray:
    """Trilinear interpolation of ``field (n_values, k)`` at points ``P (m, 3)`` → ``(m, k)``.

    Points in cells with a corner outside the inside+band region get NaN
    (``outside="nan"``) or raise :class:`MeshError` (``outside="raise"``).
    """
    return _grid.interpolate(system.origin, system.h, tuple(system.shape), system.vid, field, P,
                             outside=outside)
