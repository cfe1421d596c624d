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

Exterior band (``exterior_cells > 0``)
--------------------------------------
Points that sit in the skin's *cavities* (eyes in the eye pockets, teeth and tongue in the
mouth bag: outside the closed skin's volume) need the field there too. With
``exterior_cells = k`` the outside nodes within ``k`` cells of an inside node are unknowns
as well (Gibou conditions on both sides of every skin crossing; the inside and outside
problems stay decoupled), and the ring of nodes just beyond them gets Dirichlet values
from the least-squares *affine* fit of the skin displacements (``fit @ U``): the far field
of the air around the head, exact for constant/linear displacements, so the whole field
stays exact for them. Ring nodes also have values for interpolation.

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

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.geometry import validate_mesh
from anatomorph.tasks.poisson import _grid
from anatomorph.tasks.poisson.linsolve import SPDSolver, csr_from_arrays, csr_to_arrays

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
    Br, ring_X, fit, n_exterior : the exterior band (module docstring; ``None`` / 0 without
        it). With it, ``n_inside`` counts every unknown (inside and exterior), the ring
        nodes' values are the last ``n_ring`` field rows, and ``vid_out`` maps the grid
        nodes for points *outside* the skin (``interpolate(..., side="outside")``).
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
    Br: sp.csr_matrix | None = None      # (n_unknown, n_ring): ring Dirichlet columns
    ring_X: np.ndarray | None = None     # (n_ring, 4): [1, x, y, z] of the ring nodes
    fit: np.ndarray | None = None        # (4, n_skin): least-squares affine fit of U
    n_exterior: int = 0                  # outside-skin unknowns (included in n_inside)
    vid_out: np.ndarray | None = None    # (nx*ny*nz,) rows for points outside the skin

    @property
    def n_skin(self) -> int:
        return self.R.shape[1]

    @property
    def n_ring(self) -> int:
        return 0 if self.ring_X is None else len(self.ring_X)

    @property
    def n_values(self) -> int:
        return self.n_inside + self.Eu.shape[0] + self.n_ring

    def node_positions(self) -> np.ndarray:
        """``(n_values, 3)`` positions of the field rows."""
        P = np.empty((self.n_values, 3))
        for vid in (self.vid, self.vid_out):
            if vid is None:
                continue
            nodes = np.flatnonzero(vid >= 0)
            P[vid[nodes]] = np.stack(np.unravel_index(nodes, tuple(self.shape)), 1) * self.h + self.origin
        return P

    def to_arrays(self) -> dict:
        d = {"origin": np.asarray(self.origin, np.float64), "h": np.array(float(self.h)),
             "shape": np.asarray(self.shape, np.int64), "vid": np.asarray(self.vid, np.int64),
             "n_inside": np.array(self.n_inside, np.int64),
             "diag": np.array([self.n_crossings, self.n_dropped], np.int64)}
        d.update(self.solver.to_arrays("K", factor_format="gstrs"))
        d.update(csr_to_arrays(self.R, "R"))
        d.update(csr_to_arrays(self.Eu, "Eu"))
        d.update(csr_to_arrays(self.Eg, "Eg"))
        if self.ring_X is not None:
            d.update(csr_to_arrays(self.Br, "Br"))
            d["ring_X"] = np.asarray(self.ring_X, np.float64)
            d["fit"] = np.asarray(self.fit, np.float64)
            d["n_exterior"] = np.array(self.n_exterior, np.int64)
            d["vid_out"] = np.asarray(self.vid_out, np.int64)
        return d

    @classmethod
    def from_arrays(cls, d: dict) -> "GridSystem":
        # the store writes 0-d arrays as (1,) (np.ascontiguousarray): back to scalars
        d = dict(d)
        for k in ("h", "n_inside", "n_exterior", "K_method"):
            if k in d:
                d[k] = np.asarray(d[k]).reshape(())
        return cls(origin=np.asarray(d["origin"]), h=float(d["h"]), shape=np.asarray(d["shape"]),
                   vid=np.asarray(d["vid"]), n_inside=int(d["n_inside"]),
                   solver=SPDSolver.from_arrays(d, "K"), R=csr_from_arrays(d, "R"),
                   Eu=csr_from_arrays(d, "Eu"), Eg=csr_from_arrays(d, "Eg"),
                   n_crossings=int(d["diag"][0]), n_dropped=int(d["diag"][1]),
                   Br=csr_from_arrays(d, "Br") if "ring_X" in d else None,
                   ring_X=np.asarray(d["ring_X"]) if "ring_X" in d else None,
                   fit=np.asarray(d["fit"]) if "ring_X" in d else None,
                   n_exterior=int(d["n_exterior"]) if "ring_X" in d else 0,
                   vid_out=np.asarray(d["vid_out"]) if "ring_X" in d else None)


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


def _check_grid_inputs(V, F, spacing, exterior_cells):
    V, F = validate_mesh(V, F, name="grid Poisson skin")
    if not spacing > 0:
        raise MeshError("grid spacing must be positive")
    exterior_cells = int(exterior_cells)
    if exterior_cells < 0:
        raise MeshError("exterior_cells must be >= 0")
    return V, F, float(spacing), exterior_cells


def _crossing_arms(V, F, origin, h, shape, st):
    """The skin's crossings with the grid lines of each axis: per crossing the grid arm
    it cuts (lower node ``arm_a``, ``axis``, fraction ``s`` along it) and its triangle
    and barycentric coordinates; and the inside nodes, by a majority of the three axes'
    crossing parities. Returns ``(arm_a, axis, s, tri, bary, inside)``."""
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
    return arm_a, axis, s, tri, bary, inside


def _exterior_ring(inside, shape, st, exterior_cells, nc):
    """The exterior band (module docstring): the unknowns are the nodes within
    ``exterior_cells`` of the inside ones; the 6-neighbour ring around them is Dirichlet,
    each ring node a "crossing" at itself (theta = 1) on the arms to its unknown
    neighbours. Returns ``(unknown, ring, (arm_a, axis, s, src) of the ring arms)``."""
    from scipy.ndimage import distance_transform_edt

    N = int(np.prod(shape))
    ins3 = inside.reshape(tuple(shape))
    dist = distance_transform_edt(~ins3)
    unknown = ((dist <= exterior_cells) | ins3).ravel()
    six = np.zeros((3, 3, 3), bool)
    six[1, 1, :] = six[1, :, 1] = six[:, 1, 1] = True
    ring = np.flatnonzero(binary_dilation(unknown.reshape(tuple(shape)), structure=six).ravel()
                          & ~unknown)
    ring_src = np.full(N, -1, np.int64)
    ring_src[ring] = nc + np.arange(len(ring))
    ra, rax, rs, rsrc = [], [], [], []
    for ax in range(3):
        coord = np.unravel_index(ring, tuple(shape))[ax]
        up = ring[coord < shape[ax] - 1]           # ring node is the lower end a
        m = unknown[up + st[ax]]
        ra.append(up[m]); rax.append(np.full(m.sum(), ax)); rs.append(np.zeros(m.sum()))
        rsrc.append(ring_src[up[m]])
        dn = ring[coord > 0]                       # ring node is the upper end b
        m = unknown[dn - st[ax]]
        ra.append(dn[m] - st[ax]); rax.append(np.full(m.sum(), ax)); rs.append(np.ones(m.sum()))
        rsrc.append(ring_src[dn[m]])
    return unknown, ring, (ra, rax, rs, rsrc)


def _side_band(own, other, *, shape, origin, h, band, vc, cross_pts, uid, n_in, W):
    """Extension band of one side: the ``other``-side nodes within ``band`` cells of the
    ``own`` nodes (and every corner of the cells holding a skin vertex) get values by
    least squares from the own-side nodes and the skin crossings. Returns ``(nodes, Eu,
    Eg)``: band values ``Eu u + Eg U``."""
    pos = lambda nodes: np.stack(np.unravel_index(nodes, tuple(shape)), 1) * h + origin  # noqa: E731
    m = binary_dilation(own.reshape(tuple(shape)), structure=np.ones((3, 3, 3), bool),
                        iterations=band)
    for corner in range(8):
        bits = np.array([(corner >> 2) & 1, (corner >> 1) & 1, corner & 1])
        m[tuple((vc + bits).T)] = True
    nodes = np.flatnonzero(m.ravel() & other)
    data = np.flatnonzero(own)
    E = _grid.ls_extension(pos(nodes), np.vstack([pos(data), cross_pts]), h).tocsr()
    Ed = E[:, :len(data)].tocsr()
    Eu = sp.csr_matrix((Ed.data, uid[data][Ed.indices], Ed.indptr), shape=(len(nodes), n_in))
    return nodes, Eu, (E[:, len(data):] @ W).tocsr()


def _solver_method(method, n_in):
    """``"auto"``: splu below 40k unknowns, else cg-amg when pyamg is installed, else
    cg-ilu."""
    if method != "auto":
        return method
    if n_in < 40000:
        return "splu"
    try:
        import pyamg  # noqa: F401
        return "cg-amg"
    except ImportError:
        return "cg-ilu"


def build_grid_system(V: np.ndarray, F: np.ndarray, *, spacing: float, margin: int = 2,
                      band: int = 1, method: str = "auto", rtol: float = 1e-10,
                      origin_offset: float = ORIGIN_OFFSET, exterior_cells: int = 0) -> GridSystem:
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
    exterior_cells : also solve outside the skin up to this many cells from the inside
        nodes (cavities: eyes, teeth, tongue); 0 = inside only (module docstring)
    """
    V, F, h, exterior_cells = _check_grid_inputs(V, F, spacing, exterior_cells)
    margin = max(int(margin), exterior_cells + 2)
    lo, hi = V.min(0), V.max(0)
    origin = lo - (margin + origin_offset) * h
    shape = np.ceil((hi - origin) / h).astype(np.int64) + margin + 1
    N = int(np.prod(shape))
    st = _grid.strides(shape)
    arm_a, axis, s, tri, bary, inside = _crossing_arms(V, F, origin, h, shape, st)
    nc = len(tri)
    if not inside.any():
        raise MeshError("no grid node lies inside the skin; use a finer grid spacing")
    W = sp.csr_matrix((bary.ravel(), (np.repeat(np.arange(nc), 3), F[tri].ravel())),
                      shape=(nc, len(V)))
    src = np.arange(nc)
    unknown = inside
    ring = np.zeros(0, np.int64)
    if exterior_cells > 0:
        unknown, ring, (ra, rax, rs, rsrc) = _exterior_ring(inside, shape, st, exterior_cells, nc)
        arm_a = np.concatenate([arm_a] + ra); axis = np.concatenate([axis] + rax)
        s = np.concatenate([s] + rs); src = np.concatenate([src] + rsrc)
    K, B, uid, n_dropped = _grid.assemble(shape, unknown, arm_a, axis, s, src, nc + len(ring))
    n_in = int(unknown.sum())
    R = (B[:, :nc] @ W).tocsr()

    # extension bands: outside nodes get inside-data values (and, with the exterior
    # band, inside nodes get exterior-data values), so each side interpolates its own
    # smooth field across the skin
    pos = lambda nodes: np.stack(np.unravel_index(nodes, tuple(shape)), 1) * h + origin  # noqa: E731
    band_kw = dict(shape=shape, origin=origin, h=h, band=band,
                   vc=np.clip(np.floor((V - origin) / h).astype(np.int64), 0, shape - 2),
                   cross_pts=np.einsum("ci,cij->cj", bary, V[F[tri]]), uid=uid, n_in=n_in, W=W)
    ring_m = np.zeros(N, bool)
    ring_m[ring] = True
    band_nodes, Eu, Eg = _side_band(inside, ~inside & ~ring_m, **band_kw)
    vid = np.full(N, -1, np.int64)
    vid[inside] = uid[inside]
    vid[band_nodes] = n_in + np.arange(len(band_nodes))
    ext = {}
    if exterior_cells > 0:
        outside_unk = unknown & ~inside
        band2, Eu2, Eg2 = _side_band(outside_unk, inside, **band_kw)
        n_b = len(band_nodes) + len(band2)
        Eu, Eg = sp.vstack([Eu, Eu2]).tocsr(), sp.vstack([Eg, Eg2]).tocsr()
        vid_out = np.full(N, -1, np.int64)
        vid_out[outside_unk] = uid[outside_unk]
        vid_out[band2] = n_in + len(band_nodes) + np.arange(len(band2))
        vid_out[ring] = n_in + n_b + np.arange(len(ring))
        Va = np.hstack([np.ones((len(V), 1)), V - V.mean(0)])
        fit = np.linalg.pinv(Va)                                  # (4, n_skin)
        ring_X = np.hstack([np.ones((len(ring), 1)), pos(ring) - V.mean(0)])
        ext = dict(Br=B[:, nc:].tocsr(), ring_X=ring_X, fit=fit, vid_out=vid_out,
                   n_exterior=int(n_in - inside.sum()))
    solver = SPDSolver(K, method=_solver_method(method, n_in), rtol=rtol)
    return GridSystem(origin=origin, h=h, shape=shape, vid=vid, n_inside=n_in, solver=solver,
                      R=R, Eu=Eu, Eg=Eg, n_crossings=nc, n_dropped=n_dropped, **ext)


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
    rhs = system.R @ U2
    parts = []
    if system.ring_X is not None:
        g_ring = system.ring_X @ (system.fit @ U2)
        rhs = rhs + system.Br @ g_ring
        parts = [g_ring]
    u_in = system.solver.solve(rhs)
    u_band = system.Eu @ u_in + system.Eg @ U2
    out = np.vstack([u_in, u_band] + parts)
    return out[:, 0] if one else out


def interpolate(system: GridSystem, field: np.ndarray, P: np.ndarray, *,
                outside: str = "nan", side: str = "inside") -> np.ndarray:
    """Trilinear interpolation of ``field (n_values, k)`` at points ``P (m, 3)`` → ``(m, k)``.

    ``side="inside"`` uses the inside solution (extended one band across the skin);
    ``side="outside"`` the exterior one (systems built with ``exterior_cells > 0``), for
    points in the skin's cavities.

    Points in cells with a corner outside the inside+band region get NaN
    (``outside="nan"``) or raise :class:`MeshError` (``outside="raise"``).
    """
    if side == "inside":
        vid = system.vid
    elif side == "outside":
        if system.vid_out is None:
            raise MeshError("this grid system has no exterior band (exterior_cells=0)")
        vid = system.vid_out
    else:
        raise MeshError(f"side must be 'inside' or 'outside', got {side!r}")
    return _grid.interpolate(system.origin, system.h, tuple(system.shape), vid, field, P,
                             outside=outside)
