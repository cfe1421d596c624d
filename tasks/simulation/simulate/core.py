"""Quasistatic muscle-driven flesh simulation on linear tets (paper §10, Figs. 1, 14).

Pure core: arrays in, arrays out.

Energy (per tet, rest volume ``vol``, deformation gradient ``F = Ds Dm^-1``)
-------------------------------------------------------------------------
* Flesh: stable neo-Hookean (Smith, de Goes, Kim 2018, in the simplified form of Kim and
  Eberle's *Dynamic Deformables* notes)::

      Psi_nh = mu/2 (tr(F^T F) - 3) - mu (J - 1) + lam/2 (J - 1)^2

  with ``lam = lam_lin + mu`` so that it linearises to linear elasticity with the Lamé
  parameters of ``E, nu``. Rest-stable (zero stress at F = I).
* Muscle (transversely isotropic, in the manner of Teran et al. 2005 / Sifakis et al.
  2005: an active term along the fibre only): for every muscle slot ``s`` of the tet,
  with unit rest fibre ``a_s``, volume fraction ``w_s`` and activation ``act_s``::

      Psi_m = w_s k_s / 2 (|F a_s| - (1 - act_s c_max))^2,  k_s = k_passive + act_s k_active

  i.e. a fibre spring whose rest length is shortened, and whose stiffness grows, with
  the activation (``c_max`` the maximal contraction); at zero activation only the
  (default zero) passive fibre stiffness remains, with zero stress at rest, so zero
  activation gives exactly zero displacement.
* Inversion barrier (``Material.barrier_j``, default 0.1): ``lam * -(J - J_b)^2 log(J /
  J_b)`` for ``J < J_b``, zero above (C2; as the IPC barrier of Li et al. 2020, on the
  volume ratio). The stable neo-Hookean energy is finite at ``J = 0``, so without it a tet
  squeezed by the Dirichlet data (the jaw opening) can have its minimum past inversion,
  where the line search (which rejects ``J <= 0``) stalls.

Fibres and muscle origins (used by ``tasks/simulation/simulate/task.py``)
-------------------------------------------------------------
* A morphed model carries the template's muscle embedding (same tet topology); its fibre
  directions are the template's and must turn with the flesh: :func:`push_fibres` maps
  them by each tet's morph gradient. Left in the template frame, a fibre that was
  tangent to the template's forehead is tilted by 10-20 degrees out of a more sloped
  forehead (ict_dev_1: median ``n . a`` = +0.16..+0.35 against the skin normal, instead
  of +0.03..+0.07); in the 4-8 mm flesh layer bonded to the cranium such a fibre
  shortens most cheaply by shearing the layer, which moves the skin DOWN (observed:
  brow_raise pulled ict_dev_1's forehead down ~4 mm).
* A muscle whose origin end is held by an aponeurosis rather than by a bone under it
  (the frontalis: the galea aponeurotica, tethered by the occipitalis) gets its origin
  end anchored to the cranium: the nodes of the tets whose mean fibre parameter ``u``
  (0 = origin, :func:`tet_fibre_parameter`) is below a threshold are fixed
  (:func:`origin_anchor_nodes`). Without it a uniformly activated sheet shortens
  towards its middle, pulling its upper end (the upper forehead) down as much as it
  lifts the brow.

Solver (:func:`solve`)
----------------------
Dirichlet nodes (cranium fixed, jaw moved rigidly) are imposed exactly; the free nodes
minimise the total energy by Newton's method with a backtracking (Armijo) line search on
the energy; states with any ``J <= 0`` have infinite energy, so no accepted state has
an inverted tet. Element Hessians are made definite per element: the 9x9 neo-Hookean
Hessian in ``F`` by eigenvalue clamping (batched ``eigh``), the fibre term analytically
(its eigen-system is known: ``k`` along ``Fa``, ``k (1 - s_t/|Fa|)`` across, clamped at 0).
The sparse system is solved with SciPy's SuperLU (``splu``) or, for large models,
conjugate gradients preconditioned by pyamg smoothed aggregation. The jaw rotation and
the activations are applied in load steps (jaw at most ``max_step_deg`` per step), each
started from a linear predictor. Convergence: relative residual ``|r_free| / r_ref <=
tol`` at the last load step (an intermediate one stops at ``_STEP_TOL``: it is only the
path there) where ``r_ref`` is the largest free residual at the start of any load step (the
load the step had to equilibrate); an iteration cap per load step. Both are reported.

Extra energy terms (optional, added to every energy, gradient and Hessian evaluation):
:class:`Obstacles`, rigid closed surfaces (the eyeballs) that chosen nodes are kept out
of by a one-sided penalty, and :class:`PointTargets`, flesh points (skin vertices'
bindings) pulled towards targets that move with the load (the lid margins, see
``tasks/simulation/simulate/lids.py``). Their Hessians are node blocks added to a tet's
element matrix, so the same assembly and linear solvers carry them.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import scipy.sparse as sp

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.geometry import validate_tets
from anatomorph.tasks.joint import rotation_about_axis
from anatomorph.tasks.poisson.linsolve import seeded_sa_solver
from anatomorph.tasks.tetmesh import tet_volumes

__all__ = ["Material", "SimResult", "rest_geometry", "lame", "energy_grad_hess", "solve",
           "rotation_about_axis", "jaw_positions", "displacement_at",
           "push_fibres", "tet_fibre_parameter", "Obstacles", "PointTargets", "origin_anchor_nodes"]

_EPS = np.zeros((3, 3, 3))
_EPS[0, 1, 2] = _EPS[1, 2, 0] = _EPS[2, 0, 1] = 1.0
_EPS[0, 2, 1] = _EPS[2, 1, 0] = _EPS[1, 0, 2] = -1.0
#: d2J/dF_ij dF_kl = eps_ikm eps_jln F_mn as a (9, 81) map from vec(F) (row-major)
_HJ_MAP = np.einsum("ikm,jln->mnijkl", _EPS, _EPS).reshape(9, 81)


@dataclasses.dataclass(frozen=True)
class Material:
    """Flesh and muscle constants (SI). Only ratios matter for a Dirichlet-driven solve.

    youngs_pa : flesh Young's modulus (soft facial tissue: a few kPa to tens of kPa)
    poisson : flesh Poisson ratio (near-incompressible; 0.45 avoids locking of linear tets)
    fibre_pa : active fibre stiffness (per unit muscle volume fraction and activation)
    passive_fibre_pa : passive fibre stiffness (0: a resting muscle is as soft as flesh)
    max_contraction : ``c_max``, fibre rest length at full activation is ``1 - c_max``
    barrier_j : inversion barrier threshold: tets compressed below this volume ratio get
        the extra energy ``lam * -(J - J_b)^2 log(J / J_b)`` (``lam`` the neo-Hookean
        one; zero above ``J_b``, so it changes nothing in a state whose tets all keep
        ``J >= J_b``; 0 disables). The stable neo-Hookean energy alone stays finite at
        ``J = 0``, so where the Dirichlet data squeeze a tet (jaw opening) the unconstrained
        minimum may be inverted and the line search stalls at ``J -> 0``; the barrier
        keeps the minimum inside ``J > 0``.

    The fibre spring constant of a muscle slot is ``k_f = passive_fibre_pa + act *
    fibre_pa``, times its volume fraction.
    """

    youngs_pa: float = 10e3
    poisson: float = 0.45
    fibre_pa: float = 1e6
    passive_fibre_pa: float = 0.0
    max_contraction: float = 0.3
    barrier_j: float = 0.1


def lame(mat: Material) -> tuple[float, float]:
    """``(mu, lam)`` for the stable neo-Hookean energy (``lam = lam_lin + mu``)."""
    E, nu = mat.youngs_pa, mat.poisson
    mu = E / (2 * (1 + nu))
    lam_lin = E * nu / ((1 + nu) * (1 - 2 * nu))
    return mu, lam_lin + mu


def rest_geometry(TV, TT):
    """Shape-function gradients and rest volumes.

    Returns
    -------
    G : (t, 4, 3) float64, ``grad N_a`` of the four nodes (``F = sum_a x_a grad N_a^T``)
    vol : (t,) float64, rest volumes (positive)
    """
    TV, TT = validate_tets(TV, TT, name="rest tets", positive=True)
    Dm = np.stack([TV[TT[:, i]] - TV[TT[:, 0]] for i in (1, 2, 3)], axis=2)  # columns
    vol = np.linalg.det(Dm) / 6.0
    Dinv = np.linalg.inv(Dm)  # rows = grad N_1..3
    G = np.empty((len(TT), 4, 3))
    G[:, 1:] = Dinv
    G[:, 0] = -Dinv.sum(1)
    return G, vol


def _dFdx(G):
    """``d vec(F) / d x`` (t, 9, 12): entry (3 i + j, 3 a + k) = delta_ik G[a, j]."""
    t = len(G)
    B = np.zeros((t, 3, 3, 4, 3))
    for i in range(3):
        B[:, i, :, :, i] = G.transpose(0, 2, 1)
    return B.reshape(t, 9, 12)


def _defgrad(X, TT, G):
    return np.einsum("tai,taj->tij", X[TT], G)


def _psd_project(H):
    """Clamp the eigenvalues of symmetric (t, n, n) matrices at 0."""
    w, Q = np.linalg.eigh(H)
    if (w >= 0).all():
        return H
    w = np.maximum(w, 0.0)
    return np.matmul(Q * w[:, None, :], np.ascontiguousarray(Q.transpose(0, 2, 1)))  # contiguous: numpy's fast path


def energy_grad_hess(X, TT, G, vol, mu, lam, fib=None, fib_w=None, fib_target=None,
                     k_f=0.0, *, need_hess=True, need_grad=True, project=True, barrier=None):
    """Total energy, nodal gradient and (projected) element Hessians.

    Parameters
    ----------
    X : (n, 3) current positions; TT : (t, 4); G, vol : from :func:`rest_geometry`
    mu, lam : stable neo-Hookean constants (:func:`lame`)
    fib : (t, K, 3) unit rest fibre directions; fib_w : (t, K) volume fractions (0: none)
    fib_target : (t, K) fibre target stretch ``1 - act c_max``; k_f : fibre stiffness
    barrier : (J_b, k_b), optional: the inversion barrier ``k_b b(J)`` with
        ``b(J) = -(J - J_b)^2 log(J / J_b)`` for ``J < J_b`` (0 above; C2 at ``J_b``,
        infinite at ``J = 0``), see :class:`Material`

    Returns
    -------
    E : float (``inf`` when any tet has ``J <= 0``)
    g : (n, 3) gradient
    Ke : (t, 12, 12) projected element Hessians (node-major, xyz-minor) or None
    J : (t,) volume ratios
    """
    F = _defgrad(X, TT, G)
    J = np.linalg.det(F)
    if (J <= 0).any():
        return np.inf, None, None, J
    Ic = np.einsum("tij,tij->t", F, F)
    psi = 0.5 * mu * (Ic - 3) - mu * (J - 1) + 0.5 * lam * (J - 1) ** 2
    need_hess = need_hess and need_grad
    if need_grad:  # (the line search's evaluations need the energy alone: no stresses)
        cof = np.stack([np.cross(F[:, :, 1], F[:, :, 2]), np.cross(F[:, :, 2], F[:, :, 0]),
                        np.cross(F[:, :, 0], F[:, :, 1])], axis=2)  # dJ/dF
        P = mu * F + ((lam * (J - 1) - mu))[:, None, None] * cof
    if need_hess:
        HJ = (F.reshape(-1, 9) @ _HJ_MAP).reshape(-1, 9, 9)
        c9 = cof.reshape(-1, 9)
        H = lam * c9[:, :, None] * c9[:, None, :] + (lam * (J - 1) - mu)[:, None, None] * HJ
        H[:, np.arange(9), np.arange(9)] += mu
    if barrier is not None and barrier[0] > 0 and barrier[1] > 0:
        jb, kb = float(barrier[0]), float(barrier[1])
        on = J < jb
        if on.any():
            Jo = J[on]
            d = Jo - jb
            lg = np.log(Jo / jb)
            psi[on] += -kb * d * d * lg
            if need_grad:
                b1 = kb * (-2.0 * d * lg - d * d / Jo)
                P[on] += b1[:, None, None] * cof[on]
            if need_hess:
                b2 = kb * (-2.0 * lg - 4.0 * d / Jo + d * d / (Jo * Jo))
                co = c9[on]
                H[on] += b2[:, None, None] * co[:, :, None] * co[:, None, :] + b1[:, None, None] * HJ[on]
    if need_hess:
        H = H.reshape(-1, 3, 3, 3, 3)
    if fib is not None and k_f > 0:
        for s in range(fib.shape[1]):
            w = fib_w[:, s]
            on = w > 0
            if not on.any():
                continue
            a = fib[on, s]
            q = np.einsum("tij,tj->ti", F[on], a)
            sl = np.linalg.norm(q, axis=1)
            st = fib_target[on, s]
            kw = k_f * w[on]
            psi[on] += 0.5 * kw * (sl - st) ** 2
            if need_grad:
                coef = kw * (sl - st) / sl
                P[on] += coef[:, None, None] * np.einsum("ti,tj->tij", q, a)
            if need_hess:
                qh = q / sl[:, None]
                across = kw * (1 - st / sl)  # may be < 0 (fibre shorter than its target)
                Hq = (across[:, None, None] * np.eye(3)[None]
                      + (kw - across)[:, None, None] * np.einsum("ti,tk->tik", qh, qh))
                H[on] += np.einsum("tik,tj,tl->tijkl", Hq, a, a)
    if need_hess and project:  # definite per element: clamp the eigenvalues of the 9x9 sum
        H = _psd_project(H.reshape(-1, 9, 9)).reshape(-1, 3, 3, 3, 3)
    E = float((vol * psi).sum())
    if not need_grad:
        return E, None, None, J
    # forces: dE/dx_a = vol P grad N_a, summed per node (bincount adds in input order,
    # as np.add.at does, at a tenth of its cost)
    ge = (vol[:, None, None] * np.einsum("tij,taj->tai", P, G)).reshape(-1, 3)
    idx = TT.ravel()
    g = np.stack([np.bincount(idx, weights=ge[:, i], minlength=len(X)) for i in range(3)], axis=1)
    Ke = None
    if need_hess:
        B = _dFdx(G)  # (t, 9, 12)
        Ke = np.matmul(np.matmul(B.transpose(0, 2, 1), H.reshape(-1, 9, 9)), B)
        Ke *= vol[:, None, None]
    return E, g, Ke, J


class _Assembler:
    """CSR pattern of the free-dof stiffness; element entries summed by bincount.

    A node's three dofs are free or fixed together, so the pattern is that of the free
    node pairs sharing a tet, each a dense 3x3 block: it is found on the 16 node pairs of
    a tet (not its 144 dof pairs), and an element entry ``(3 a + r, 3 b + s)`` of the
    block ``p`` (row node ``i``, ``m_i`` blocks in that row, ``p`` the ``j``-th of them)
    goes to the CSR slot ``9 bptr_i + 3 m_i r + 3 j + s`` (rows sorted, columns sorted
    within a row). Each slot sums its element entries in their input order."""

    def __init__(self, TT, n_nodes, free_mask):
        TT = np.asarray(TT, np.int64)
        free_mask = np.asarray(free_mask, bool)
        nmap = -np.ones(n_nodes, np.int64)
        nmap[free_mask] = np.arange(int(free_mask.sum()))
        nf = int(free_mask.sum())
        self.n = 3 * nf
        self.free_dofs = np.flatnonzero(np.repeat(free_mask, 3))
        ln = nmap[TT]  # (t, 4) free node index or -1
        br = np.repeat(ln, 4, axis=1)  # (t, 16): block (a, b) at 4 a + b
        bc = np.tile(ln, (1, 4))
        bkey = br * nf + bc
        bkey[(br < 0) | (bc < 0)] = -1
        ub, binv = np.unique(bkey.ravel(), return_inverse=True)
        has_neg = len(ub) and ub[0] < 0
        if has_neg:
            ub, binv = ub[1:], binv - 1  # -1: an entry of a fixed node
        brow, bcol = ub // max(nf, 1), ub % max(nf, 1)
        bptr = np.zeros(nf + 1, np.int64)
        np.cumsum(np.bincount(brow, minlength=nf), out=bptr[1:])
        m = np.diff(bptr)
        j = np.arange(len(ub)) - bptr[brow]
        base = 9 * bptr[brow] + 3 * j  # (blocks,): slot of entry (r, s) = base + 3 m r + s
        step = 3 * m[brow]
        binv = binv.reshape(-1, 4, 4)  # (t, a, b)
        ok = binv >= 0
        rs = np.arange(3)
        # slot of the element entry (t, 3 a + r, 3 b + s), laid out as Ke (t, 12, 12)
        slot = (base[np.maximum(binv, 0)][:, :, None, :, None]
                + step[np.maximum(binv, 0)][:, :, None, :, None] * rs[None, None, :, None, None]
                + rs[None, None, None, None, :])
        keep = np.broadcast_to(ok[:, :, None, :, None], slot.shape).reshape(-1)
        self.keep = keep
        self.inv = slot.reshape(-1)[keep]
        self.nnz = 9 * len(ub)
        cols = 3 * bcol[:, None] + rs[None]  # (blocks, 3) the columns of a block
        indices = np.empty(self.nnz, np.int64)
        for r in range(3):  # row 3 i + r: the blocks of row i in order, 3 columns each
            idx = (9 * bptr[brow] + 3 * m[brow] * r + 3 * j)[:, None] + rs[None]
            indices[idx.ravel()] = cols.ravel()
        self.indices = indices.astype(np.int32) if self.n < 2 ** 31 else indices
        rowlen = np.repeat(3 * m, 3)
        self.indptr = np.zeros(self.n + 1, self.indices.dtype)
        np.cumsum(rowlen, out=self.indptr[1:])

    def matrix(self, Ke):
        vals = np.bincount(self.inv, weights=Ke.reshape(-1)[self.keep], minlength=self.nnz)
        return sp.csr_matrix((vals, self.indices, self.indptr), shape=(self.n, self.n))


class _LinearSolver:
    """``K d = b`` for the free dofs: SuperLU (factorised every call) or conjugate gradients
    preconditioned by a pyamg smoothed-aggregation hierarchy with the six rigid-body modes
    of the free nodes as near-null space; the hierarchy is rebuilt only when CG needed
    more than ``rebuild_its`` iterations with the old one (it is a preconditioner: the
    system solved is always the current K)."""

    def __init__(self, method, P_free, rebuild_its=40):
        self.method = method
        self.ml = None
        self.rebuild_its = rebuild_its
        self.cg_iterations = []
        if method == "amg":
            c = P_free - P_free.mean(0)
            n = len(c)
            B = np.zeros((3 * n, 6))
            for i in range(3):
                B[i::3, i] = 1.0
            B[0::3, 3], B[1::3, 3] = -c[:, 1], c[:, 0]
            B[1::3, 4], B[2::3, 4] = -c[:, 2], c[:, 1]
            B[0::3, 5], B[2::3, 5] = c[:, 2], -c[:, 0]
            self.B = B

    def __call__(self, K, b, rtol):
        import scipy.sparse.linalg as sla

        self.ok = True
        if self.method == "splu":
            return sla.splu(K.tocsc(), permc_spec="COLAMD").solve(b)

        if self.ml is None:
            # seeded: the hierarchy, and so the solve's bytes, are the same on every run
            self.ml = seeded_sa_solver(
                K, B=self.B, symmetry="symmetric", strength=("symmetric", {"theta": 0.0}),
                max_coarse=300, coarse_solver="splu")
        its = [0]

        def cb(_):
            its[0] += 1

        x, info = sla.cg(K, b, rtol=rtol, maxiter=400, M=self.ml.aspreconditioner(), callback=cb)
        self.cg_iterations.append(its[0])
        if its[0] > self.rebuild_its:
            self.ml = None
        self.ok = info == 0
        return x


def jaw_positions(P, point, axis, opening_deg, shift=None) -> np.ndarray:
    """Points ``P`` rotated by the jaw opening: by ``-opening_deg`` about ``axis`` through
    ``point`` (the template convention: axis left -> right condyle, +Z, so a positive
    opening moves the chin down and back), then moved by ``shift`` (3,) when given (the
    condyles' slide, :func:`tasks.joint.slide_offset`)."""
    R = rotation_about_axis(axis, -np.radians(opening_deg))
    p0 = np.asarray(point, np.float64)
    X = (np.asarray(P, np.float64) - p0) @ R.T + p0
    return X if shift is None else X + np.asarray(shift, np.float64)


@dataclasses.dataclass
class SimResult:
    """X : (n, 3) deformed positions; report : dict (iterations, residuals, timing)."""

    X: np.ndarray
    report: dict


class _ContactState:
    """The contact of one load step: the :class:`contact.Contact`, the rigid parts'
    positions of this load step and the dof -> free dof map (for its Hessian)."""

    def __init__(self, contact, parts_Y, free_map):
        self.contact, self.parts_Y, self.free_map = contact, parts_Y, free_map
        self.stats = {"pairs_max": 0, "active_max": 0, "step_capped": 0, "min_distance": np.inf}
        #: the barrier's ``(E, g, K, dmin)`` at the last state whose gradient was asked
        #: for, keyed by that state's array: a Newton iteration asks for the gradient at
        #: the accepted state and then for the Hessian at the same state
        self.last = None

    def positions(self, X):
        return self.contact.positions(X, self.parts_Y)

    def motion(self, D):
        """The contact points' motion for a node motion ``D`` (the parts stay)."""
        DY = np.zeros((self.contact.n_points, 3))
        DY[:self.contact.n_skin] = np.einsum("sj,sjk->sk", self.contact.bary, D[self.contact.tri])
        return DY


def _total(X, args, barrier, cs, *, terms=(), pairs=None, Y=None, need_hess=False, need_grad=True,
           project=True, contact_hessian="gauss_newton"):
    """Flesh energy, the extra terms (:func:`_with_terms`) and the contact barrier: ``(E, g,
    Ke, J, Kc)`` (``Kc`` the contact's free-dof Hessian or None). ``pairs``: the contact
    pairs to use (default: those within reach at ``X``); ``Y``: the contact points at ``X``
    when known; ``contact_hessian``: the contact pairs' Hessian
    (:meth:`contact.Contact.energy`)."""
    E, g, Ke, J = _with_terms(terms, X, energy_grad_hess(X, *args, need_hess=need_hess, need_grad=need_grad,
                                                         project=project, barrier=barrier),
                              need_hess=need_hess, need_grad=need_grad)
    if cs is None or not np.isfinite(E):
        return E, g, Ke, J, None
    if need_grad and cs.last is not None and cs.last[0] is X and (not need_hess or cs.last[2] == contact_hessian):
        Ec, gc, Kc, dmin = cs.last[1]
    else:
        Y = cs.positions(X) if Y is None else Y
        P = cs.contact.pairs(Y) if pairs is None else pairs
        # with the gradient, the Hessian too (a few hundred pairs' outer products): the
        # Newton iteration asks for it at this very state next
        Ec, gc, Kc, dmin = cs.contact.energy(Y, P, need_grad=need_grad, need_hess=need_grad,
                                             free_map=cs.free_map, hessian=contact_hessian)
        if need_grad and np.isfinite(Ec):
            cs.last = (X, (Ec, gc, Kc, dmin), contact_hessian)
            cs.stats["min_distance"] = min(cs.stats["min_distance"], dmin)
            cs.stats["pairs_max"] = max(cs.stats["pairs_max"], len(P))
            cs.stats["active_max"] = max(cs.stats["active_max"], cs.contact.last_active)
    if not np.isfinite(Ec):
        return np.inf, None, None, J, None
    if need_grad:
        g = g + gc
    return E + Ec, g, Ke, J, (Kc if need_hess else None)


def _newton(X, TT, G, vol, mu, lam, fib, fib_w, target, k_f, free, asm, *, r_ref, tol,
            max_iter, lin, log, exact_below: float = np.inf, barrier=None, terms=(), cs=None):
    """Newton iterations of one load step. While the relative residual is below
    ``exact_below`` (default: always) the exact Hessian is tried first (clamping the
    zero-energy rotation modes of stressed elements costs quadratic convergence, and the
    clamp's batched ``eigh`` costs more than the rest of the assembly) and the
    eigenvalue-clamped one is used whenever the exact one does not give a descent
    direction; above it, the clamped one only. With contact (``cs``), the barrier's energy,
    gradient and Hessian are added (exact with the exact system below
    :data:`CONTACT_EXACT_BELOW`, else Gauss-Newton), and every step is first capped below
    the earliest time of impact of the pairs it may bring within reach
    (:meth:`contact.Contact.max_step`), whose barrier the line search then evaluates."""
    its, hist, ls_total, n_exact = 0, [], 0, 0
    log = log or (lambda m: None)
    args = (TT, G, vol, mu, lam, fib, fib_w, target, k_f)
    E, g, _, J, _ = _total(X, args, barrier, cs, terms=terms)
    if not np.isfinite(E):
        raise MeshError("inverted tets or touching skin in the starting state of a load step")

    def contact_hessian(project, rel):
        # the contact pairs' exact Hessians only near the solution, Gauss-Newton else
        # (contact.Contact.energy)
        return "exact" if not project and rel < min(exact_below, CONTACT_EXACT_BELOW) else "gauss_newton"

    def system(project, rel):
        _, _, Ke, _, Kc = _total(X, args, barrier, cs, terms=terms, need_hess=True, project=project,
                                 contact_hessian=contact_hessian(project, rel))
        K = asm.matrix(Ke)
        return K if Kc is None else K + Kc

    while True:
        r = g[free].ravel()
        rel = float(np.linalg.norm(r) / r_ref) if r_ref > 0 else 0.0
        hist.append(rel)
        if rel <= tol or its >= max_iter:
            break
        rtol = 1e-2 * min(1.0, rel)
        d, slope = None, 0.0
        if rel < exact_below:
            d = -lin(system(False, rel), r, rtol)
            slope = float(r @ d)
            if lin.ok and slope < 0:
                n_exact += 1
            else:
                d = None
        if d is None:
            K = system(True, rel)
            d = -lin(K, r, rtol)
            slope = float(r @ d)
            if slope >= 0:  # inexact solve, not a descent direction: gradient step
                d = -r * (1.0 / max(np.abs(K.diagonal()).max(), 1e-30))
                slope = float(r @ d)
        D = np.zeros_like(X)
        D[free] = d.reshape(-1, 3)
        alpha, ok, pairs, Y, DY = 1.0, False, None, None, None
        if cs is not None:  # the step capped below its earliest impact
            Y, DY = cs.positions(X), cs.motion(D)
            pairs = cs.contact.pairs(Y, DY)  # every pair that may come within reach on the way
            alpha = cs.contact.max_step(Y, DY, pairs)
            if alpha < 1.0:
                cs.stats["step_capped"] += 1
        for _ in range(40):
            En, _g, _k, _j, _c = _total(X + alpha * D, args, barrier, cs, terms=terms, pairs=pairs,
                                        Y=None if cs is None else Y + alpha * DY, need_grad=False)
            ls_total += 1
            if np.isfinite(En) and En <= E + 1e-4 * alpha * slope + 1e-14 * abs(E):
                ok = True
                break
            alpha *= 0.5
        its += 1
        if not ok:
            log(f"line search failed at iteration {its} (rel residual {rel:.2e})")
            break
        X = X + alpha * D
        # the step's pairs hold every pair within reach anywhere on it, so at its end too;
        # the contact Hessian made with this gradient is the one the next exact system
        # asks for while the residual stays on this side of the threshold
        E, g, _, J, _ = _total(X, args, barrier, cs, terms=terms, pairs=pairs,
                               Y=None if cs is None else Y + alpha * DY,
                               contact_hessian=contact_hessian(False, rel))
    return X, {"iterations": its, "rel_residual": hist[-1], "history": hist,
               "line_search_evals": ls_total, "exact_hessian_iterations": n_exact,
               "energy": E, "min_J": float(J.min())}


def solve(TV, TT, *, fixed_nodes, jaw_nodes=(), jaw_point=None, jaw_axis=None,
          jaw_deg: float = 0.0, jaw_slide=None, fib=None, fib_w=None, fib_act=None,
          material: Material = Material(), tol: float = 1e-6, max_iter: int = 30,
          max_step_deg: float = 5.0, method: str = "auto", log=None,
          obstacles: "Obstacles | None" = None, targets: "PointTargets | None" = None,
          contact=None) -> SimResult:
    """Quasistatic equilibrium of the flesh under muscle activation and jaw rotation.

    Parameters
    ----------
    TV : (n, 3) rest nodes; TT : (t, 4) positively oriented tets
    fixed_nodes : (p,) int, nodes held at rest (cranium)
    jaw_nodes : (q,) int, nodes moved rigidly by the jaw rotation (:func:`jaw_positions`)
    jaw_point, jaw_axis : (3,) a point on the joint axis and its direction
    jaw_deg : opening angle (degrees)
    jaw_slide : optional function of the opening angle (degrees) -> (3,) translation of the
    jaw after its rotation (the condyles' slide, :func:`tasks.joint.slide_offset`); every
    load step moves the jaw to its pose at that step's angle
    fib : (t, K, 3) unit fibre directions; fib_w : (t, K) volume fractions in [0, 1];
    fib_act : (t, K) activations in [0, 1]
    material : :class:`Material`; tol : relative residual tolerance; max_iter : Newton
    iteration cap per load step; max_step_deg : largest jaw increment per load step;
    method : "splu", "amg" or "auto" (splu up to 6000 free dofs)
    obstacles : :class:`Obstacles`, optional: closed rigid surfaces (the eyeballs) that
        the given nodes must stay outside of (a one-sided penalty, see the class)
    targets : :class:`PointTargets`, optional: points of the flesh pulled towards targets
        that move from rest with the load (the lid margins, see the class)
    contact : :class:`contact.Contact` of the same rest nodes, or None (no contact): the
        skin is then kept from crossing itself and the rigid parts (the parts moving with
        the jaw are turned with it in each load step); a load step's start (the predictor,
        or the Dirichlet data alone) must be reached from the last state without a crossing
        (:meth:`contact.Contact.max_step`), else the load step is halved

    Returns
    -------
    SimResult
    """
    t0 = time.perf_counter()
    log = log or (lambda m: None)
    TV = np.asarray(TV, np.float64)
    TT = np.asarray(TT, np.int64)
    n = len(TV)
    G, vol = rest_geometry(TV, TT)
    mu, lam = lame(material)
    barrier = (material.barrier_j, lam) if material.barrier_j > 0 else None
    fixed_nodes, jaw_nodes, free = _dirichlet(n, fixed_nodes, jaw_nodes, jaw_deg, jaw_point, jaw_axis)
    K, fib, fib_w, fib_act = _fibres(fib, fib_w, fib_act)
    asm = _Assembler(TT, n, free)
    if method == "auto":
        method = "splu" if asm.n <= 6000 else "amg"
    lin = _LinearSolver(method, TV[free])
    n_steps = max(1, int(np.ceil(abs(jaw_deg) / max_step_deg - 1e-9)))
    any_act = K and bool((fib_act * fib_w > 0).any())
    if K:  # per-slot spring constants (energy_grad_hess takes them as weights, k_f = 1)
        fib_k = fib_w * (material.passive_fibre_pa + fib_act * material.fibre_pa)
    else:
        fib_k = None
    X = TV.copy()
    steps = []
    r_ref = 0.0
    diag = float(np.linalg.norm(TV.max(0) - TV.min(0)))
    r_floor = 1e-12 * mu * diag ** 2  # round-off level of the rest residual
    t_setup = time.perf_counter() - t0
    # n_split: halvings in all (reported); n_halved: those of the load step being tried,
    # the limit's count (a long opening may halve many of its steps once each)
    s_done, ds, k, n_split, n_halved = 0.0, 1.0 / n_steps, 0, 0, 0
    free_map = -np.ones(3 * n, np.int64)
    free_map[asm.free_dofs] = np.arange(asm.n)

    def parts_at(load):
        if contact is None:
            return None
        if len(jaw_nodes) and jaw_deg:
            deg = load * jaw_deg
            shift = None if jaw_slide is None else jaw_slide(deg)
            return contact.part_positions(lambda P: jaw_positions(P, jaw_point, jaw_axis, deg, shift))
        return contact.part_positions()

    parts_prev = parts_at(0.0)
    cs_stats, n_unchecked = [], 0
    while s_done < 1.0 - 1e-12:
        s = min(1.0, s_done + ds)
        target = 1.0 - s * fib_act * material.max_contraction if K else None
        terms = [t for t in (obstacles, None if targets is None else targets.at_load(s)) if t is not None]
        Xn = X.copy()
        if len(jaw_nodes) and jaw_deg:
            Xn[jaw_nodes] = jaw_positions(TV[jaw_nodes], jaw_point, jaw_axis, s * jaw_deg,
                                          None if jaw_slide is None else jaw_slide(s * jaw_deg))
        Xn[fixed_nodes] = TV[fixed_nodes]
        dD = Xn - X
        cs = None if contact is None else _ContactState(contact, parts_at(s), free_map)
        cs_prev = None if contact is None else _ContactState(contact, parts_prev, free_map)
        args = (TT, G, vol, mu, lam, fib, fib_k, target, 1.0)
        # at rest every element Hessian is already positive semi-definite (the flesh's
        # rotation modes are its zero eigenvalues, a shortening fibre adds stiffness, no
        # barrier or obstacle acts): the eigenvalue clamp would change only round-off
        E, g, Ke, J, Kc = _total(X, args, barrier, cs_prev, terms=terms, need_hess=True,
                                 project=bool(np.any(X != TV)))
        # load of this step: free residual with the Dirichlet nodes moved (linearised)
        r0 = g[free].ravel() + _free_rows_times(Ke, TT, dD, free, asm)
        r_ref = max(r_ref, float(np.linalg.norm(r0)))
        if r_ref <= r_floor:  # no load (zero activation, no jaw motion): rest is exact
            k += 1
            steps.append({"step": k, "load": s, "iterations": 0, "rel_residual": 0.0, "history": [0.0]})
            X, s_done = Xn, s
            parts_prev = None if cs is None else cs.parts_Y
            continue
        betas = (1.0, 0.5, 0.25, 0.0)
        Dp = np.zeros_like(X)
        if contact is not None and not dD.any():
            # the data move nothing: Newton's first step from here is the predictor, with
            # its impact check, so scaled predictors (each checked for crossings) are not tried
            betas = (0.0,)
        else:
            Km = asm.matrix(Ke)
            d = -lin(Km if Kc is None else Km + Kc, r0, 1e-6)
            Dp[free] = d.reshape(-1, 3)
        Xs, fallback = None, None
        for beta in betas:
            cand = Xn + beta * Dp
            if not (tet_volumes(cand, TT) > 0).all():
                continue
            ok, apart = _reachable(X, cand, cs_prev, cs)
            if ok:
                Xs = cand
                break
            if apart and fallback is None:
                fallback = cand
        if Xs is None and fallback is not None and n_halved >= _UNCHECKED_AFTER:
            # small load steps still cross on the way (the Dirichlet data alone bring a part
            # through the skin): go on from a start whose pairs are apart, and say so
            Xs = fallback
            n_unchecked += 1
        if Xs is None:  # the increment inverts tets or crosses the skin: halve the load step
            n_split += 1
            n_halved += 1
            if n_halved > 8:
                raise MeshError(f"the jaw rotation inverts tets even in steps of "
                                f"{ds * abs(jaw_deg):.3g} degrees (from {s_done * jaw_deg:.3g} degrees)")
            ds *= 0.5
            continue
        n_halved = 0
        X, info = _newton(Xs, TT, G, vol, mu, lam, fib, fib_k, target, 1.0,
                          free, asm, r_ref=r_ref, tol=tol if s >= 1.0 - 1e-12 else max(tol, _STEP_TOL),
                          max_iter=max_iter, lin=lin,
                          log=log, barrier=barrier, terms=terms, cs=cs)
        if cs is not None:
            parts_prev = cs.parts_Y
            info["contact"] = dict(cs.stats, min_distance=float(cs.stats["min_distance"]))
            cs_stats.append(info["contact"])
        k += 1
        info["step"], info["load"] = k, s
        steps.append(info)
        s_done = s
        ds = min(2.0 * ds, 1.0 / n_steps)  # grow back after a halving
        log(f"load step {k} (load {s:.3f}): {info['iterations']} Newton iterations, rel "
            f"residual {info['rel_residual']:.2e}")
    if obstacles is not None:
        steps[-1]["obstacle_penetration_m"] = obstacles.max_penetration(X)
    if targets is not None:
        steps[-1]["target_miss_m"] = targets.at_load(1.0).miss(X)
    report = _solve_report(X, TV, TT, vol, steps, tol=tol, max_iter=max_iter, r_ref=r_ref, n_split=n_split,
                           method=method, lin=lin, asm=asm, material=material, any_act=any_act,
                           t_setup=t_setup, t0=t0)
    report["contact"] = _contact_report(contact, X, parts_prev, cs_stats)
    if contact is not None:
        report["contact"]["load_steps_started_unchecked"] = n_unchecked
    return SimResult(X=X, report=report)


_flesh_energy = energy_grad_hess


def _with_terms(terms, X, out, *, need_hess=True, need_grad=True, project=True, barrier=None):
    """``energy_grad_hess``'s ``(E, g, Ke, J)`` plus the extra energy terms (each with an
    ``add`` like :meth:`Obstacles.add`); an inverted state stays ``inf``."""
    if not terms or not np.isfinite(out[0]):
        return out
    for t in terms:
        out = t.add(X, *out, need_hess=need_hess, need_grad=need_grad)
    return out


def _node_hosts(TT, n):
    """(host tet, slot in it) of every node: the first tet holding it (-1: none)."""
    TT = np.asarray(TT, np.int64)
    host = np.full(n, -1, np.int64)
    slot = np.zeros(n, np.int64)
    host[TT.ravel()[::-1]] = np.repeat(np.arange(len(TT)), 4)[::-1]
    slot[TT.ravel()[::-1]] = np.tile(np.arange(4), len(TT))[::-1]
    return host, slot


def _median_edge(TV, TT) -> float:
    e = np.linalg.norm(TV[TT[:, [1, 2, 3, 2, 3, 3]]] - TV[TT[:, [0, 0, 0, 1, 1, 2]]], axis=2)
    return float(np.median(e))


class PointTargets:
    """Points of the flesh, each a fixed combination of up to three nodes
    (``x = sum_j b_j X[n_j]``, a skin vertex's binding), pulled towards a target that
    moves from the point's rest position by the load fraction ``s`` of ``D``::

        Psi = k / 2 * |x - (x_rest + s D)|^2   per point,

    ``k = stiffness_rel * mu * h`` (``h`` the median tet edge): far stiffer than the
    flesh around one node, softer than :class:`Obstacles` (an obstacle in the way wins).
    Zero ``D`` gives no force. The Hessian ``k b_j b_l I`` couples the point's nodes; it
    goes into a tet holding all of them (a skin triangle's nodes are one tet's face),
    else only its diagonal blocks ``k b_j^2 I`` into each node's own tet (a positive
    semi-definite stand-in: Newton then converges more slowly, to the same minimum).

    Parameters
    ----------
    nodes : (k, 3) int; bary : (k, 3) float; D : (k, 3) target displacement at full load
    TV, TT : rest tets; mu : the flesh's shear modulus
    """

    def __init__(self, nodes, bary, D, TV, TT, mu, *, stiffness_rel: float = 1e2):
        from anatomorph.tasks.geometry import TET_FACES

        TV = np.asarray(TV, np.float64)
        TT = np.asarray(TT, np.int64)
        self.nodes = np.asarray(nodes, np.int64).reshape(-1, 3)
        self.bary = np.asarray(bary, np.float64).reshape(-1, 3)
        self.D = np.asarray(D, np.float64).reshape(-1, 3)
        self.rest = np.einsum("kj,kji->ki", self.bary, TV[self.nodes])
        self.k = float(stiffness_rel) * mu * _median_edge(TV, TT)
        self.s = 1.0  # the load fraction (:meth:`at_load`)
        self.host, self.slot = _node_hosts(TT, len(TV))
        # a tet with all three nodes of a point on one face: its index and the slots
        fk = np.sort(TT[:, TET_FACES].reshape(-1, 3), axis=1)
        key = (fk[:, 0] * len(TV) + fk[:, 1]) * len(TV) + fk[:, 2]
        order = np.argsort(key, kind="stable")
        pk = np.sort(self.nodes, axis=1)
        q = (pk[:, 0] * len(TV) + pk[:, 1]) * len(TV) + pk[:, 2]
        pos = np.clip(np.searchsorted(key[order], q), 0, len(key) - 1)
        found = key[order][pos] == q
        self.face_tet = np.where(found, order[pos] // 4, -1)
        tt = TT[np.maximum(self.face_tet, 0)]
        self.face_slot = np.stack([np.where(found, np.argmax(tt == self.nodes[:, j:j + 1], axis=1), 0)
                                   for j in range(3)], axis=1)

    def at_load(self, s: float) -> "PointTargets":
        """The same points with the targets at load fraction ``s``."""
        other = object.__new__(PointTargets)
        other.__dict__.update(self.__dict__)
        other.s = float(s)
        return other

    def add(self, X, E, g, Ke, J, *, need_hess=True, need_grad=True):
        """``(E, g, Ke, J)`` with the springs added (``g``, ``Ke`` in place when given)."""
        if not len(self.nodes):
            return E, g, Ke, J
        x = np.einsum("kj,kji->ki", self.bary, X[self.nodes])
        r = x - (self.rest + self.s * self.D)
        E = E + 0.5 * self.k * float((r * r).sum())
        if need_grad and g is not None:
            for j in range(3):
                np.add.at(g, self.nodes[:, j], self.k * self.bary[:, j:j + 1] * r)
        if need_hess and Ke is not None:
            fnd = self.face_tet >= 0
            for j in range(3):
                for l in range(3):
                    w = self.k * self.bary[:, j] * self.bary[:, l]
                    if j == l:  # points without a common tet: the diagonal blocks only
                        t = np.where(fnd, self.face_tet, self.host[self.nodes[:, j]])
                        a = np.where(fnd, self.face_slot[:, j], self.slot[self.nodes[:, j]])
                        for i in range(3):
                            np.add.at(Ke, (t, 3 * a + i, 3 * a + i), w)
                    elif fnd.any():
                        t, a, b = self.face_tet[fnd], self.face_slot[fnd, j], self.face_slot[fnd, l]
                        for i in range(3):
                            np.add.at(Ke, (t, 3 * a + i, 3 * b + i), w[fnd])
        return E, g, Ke, J

    def miss(self, X) -> float:
        """The largest distance of a point from its target (m)."""
        if not len(self.nodes):
            return 0.0
        x = np.einsum("kj,kji->ki", self.bary, X[self.nodes])
        return float(np.linalg.norm(x - (self.rest + self.s * self.D), axis=1).max())


class Obstacles:
    """Closed rigid surfaces (the eyeballs) that some nodes must stay outside of.

    A one-sided penalty per node ``i`` on the surface of its obstacle::

        Psi_i = k / 2 * (gap - phi(x_i))^2   when phi(x_i) < gap, else 0,

    ``phi`` the signed distance to the surface (positive outside: exact distance to the
    closest point, sign from the winding number), ``gap`` a clearance that keeps the
    nodes' triangles (chords of a curved surface) outside too (per node at most its
    rest distance, so the rest state feels no force; a node inside at rest is left out), ``k`` a stiffness far
    above the flesh's nodal stiffness (``stiffness_rel * mu * h``, ``h`` the median tet
    edge), so the nodes stop at the surface and slide along it: a lid closing over the
    eyeball follows the globe instead of passing through it. Its Hessian is the
    Gauss-Newton ``k n n^T`` (``n`` the unit gradient of ``phi``: exact for a plane,
    positive semi-definite), added to one tet's diagonal block of the node, so the
    assembly of the flesh's element matrices carries it.

    Parameters
    ----------
    meshes : list of (V, F) closed, outward surfaces (the rest frame of the tets)
    nodes : list of (p_k,) int arrays, the nodes each surface keeps out
    TV, TT : the rest tets (host tets for the Hessian blocks, edge length for ``k``)
    mu : the flesh's shear modulus (:func:`lame`)
    """

    def __init__(self, meshes, nodes, TV, TT, mu, *, gap: float = 3e-4, stiffness_rel: float = 1e3):
        from anatomorph.tasks.geometry import MeshTree

        TT = np.asarray(TT, np.int64)
        TV = np.asarray(TV, np.float64)
        self.trees = [MeshTree(V, F) for V, F in meshes]
        self.nodes, self.gaps = [], []
        for tree, nd in zip(self.trees, nodes):
            nd = np.asarray(nd, np.int64)
            phi0 = self._phi(tree, TV[nd])[0] if len(nd) else np.zeros(0)
            keep = phi0 >= 0  # a node already inside at rest is not this surface's
            self.nodes.append(nd[keep])
            self.gaps.append(np.minimum(float(gap), phi0[keep]))  # no force at rest
        self.k = float(stiffness_rel) * mu * _median_edge(TV, TT)
        self.host, self.slot = _node_hosts(TT, len(TV))

    def _phi(self, tree, P):
        """Signed distance (positive outside) and its unit gradient at ``P``."""
        d, fi, C = tree.closest_points(P)
        inside = tree.winding_number(P) > 0.5
        n = P - C
        nn = np.linalg.norm(n, axis=1)
        on = nn > 1e-12
        n[on] /= nn[on, None]
        if (~on).any():  # on the surface: the face normal
            V, F = tree.V, tree.F
            fn = np.cross(V[F[fi[~on], 1]] - V[F[fi[~on], 0]], V[F[fi[~on], 2]] - V[F[fi[~on], 0]])
            n[~on] = fn / np.linalg.norm(fn, axis=1, keepdims=True)
        n[inside & on] *= -1.0  # inside: phi grows towards the closest point
        return np.where(inside, -d, d), n

    def add(self, X, E, g, Ke, J, *, need_hess=True, need_grad=True):
        """``(E, g, Ke, J)`` with the penalty added (``g``, ``Ke`` in place when given)."""
        for tree, nodes, gap in zip(self.trees, self.nodes, self.gaps):
            if not len(nodes):
                continue
            phi, n = self._phi(tree, X[nodes])
            on = phi < gap
            if not on.any():
                continue
            dpen = gap[on] - phi[on]
            E = E + 0.5 * self.k * float((dpen ** 2).sum())
            if need_grad and g is not None:
                np.add.at(g, nodes[on], -self.k * dpen[:, None] * n[on])
            if need_hess and Ke is not None:
                t, a = self.host[nodes[on]], self.slot[nodes[on]]
                H = self.k * np.einsum("pi,pj->pij", n[on], n[on])
                for i in range(3):
                    for j in range(3):
                        np.add.at(Ke, (t, 3 * a + i, 3 * a + j), H[:, i, j])
        return E, g, Ke, J

    def max_penetration(self, X) -> float:
        """The deepest node inside its surface (m, 0 when none is)."""
        worst = 0.0
        for tree, nodes in zip(self.trees, self.nodes):
            if len(nodes):
                worst = max(worst, float(-self._phi(tree, X[nodes])[0].min()))
        return worst


#: relative residual below which the contact pairs' exact Hessians join the exact
#: system (:func:`_newton`; Gauss-Newton above it and in the clamped one)
CONTACT_EXACT_BELOW = 1e-2
#: relative residual an intermediate load step stops at: those states are only the
#: continuation's path (each next step's linear predictor corrects what is left), the
#: last load step alone is solved to the solve's ``tol``
_STEP_TOL = 1e-3
#: load-step halvings after which a start reached through a crossing is taken (when its
#: pairs are all apart) rather than halving further
_UNCHECKED_AFTER = 3


def _reachable(X0, X1, cs0, cs1) -> tuple[bool, bool]:
    """``(clear, apart)``: whether the straight path from the state ``X0`` (parts of
    ``cs0``) to ``X1`` (parts of ``cs1``) crosses no contact and ends with every pair apart,
    and whether every pair is apart at ``X1`` (both True without contact)."""
    if cs0 is None:
        return True, True
    c = cs0.contact
    Y0, Y1 = cs0.positions(X0), cs1.positions(X1)
    apart = bool(np.isfinite(c.energy(Y1, c.pairs(Y1), need_grad=False)[0]))
    return apart and c.max_step(Y0, Y1 - Y0) >= 1.0, apart


def _contact_report(contact, X, parts_Y, stats) -> dict:
    """The contact's settings and figures: pairs within reach and active at the end, the
    smallest distance, steps capped by an impact (per solve)."""
    if contact is None:
        return {"enabled": False}
    Y = contact.positions(X, parts_Y)
    P = contact.pairs(Y)
    d = contact.distances(Y, P)[0] if len(P) else np.zeros(0)
    h = P.h_all if len(P) else np.zeros(0)
    return {"enabled": True, "dhat_m": contact.dhat, "stiffness_pa": contact.stiffness,
            "rest_frac": contact.rest_frac, "n_points": int(contact.n_points),
            "n_triangles": int(len(contact.F)), "final_pairs": int(len(P)),
            "final_active": int((d < h).sum()),
            "final_min_distance_m": float(d.min()) if len(d) else None,
            "steps_capped_by_impact": int(sum(s["step_capped"] for s in stats)),
            "max_active_pairs": int(max([s["active_max"] for s in stats], default=0))}


def _dirichlet(n, fixed_nodes, jaw_nodes, jaw_deg, jaw_point, jaw_axis):
    """(fixed nodes, jaw nodes, free mask): the cranium's nodes stay at rest, the jaw's
    move with it; the problem must be anchored and keep some free nodes."""
    dmask = np.zeros(n, bool)
    fixed_nodes = np.asarray(fixed_nodes, np.int64)
    jaw_nodes = np.asarray(jaw_nodes, np.int64)
    dmask[fixed_nodes] = True
    dmask[jaw_nodes] = True
    free = ~dmask
    if not free.any():
        raise MeshError("every node is a Dirichlet node")
    if not dmask.any():
        raise MeshError("no Dirichlet nodes: the problem is not anchored")
    if jaw_deg and len(jaw_nodes) and (jaw_point is None or jaw_axis is None):
        raise MeshError("jaw rotation needs the joint point and axis")
    return fixed_nodes, jaw_nodes, free


def _fibres(fib, fib_w, fib_act):
    """(slots per tet, unit fibres, weights, activations): weights and activations
    clipped to [0, 1], a slot without a direction gets weight 0."""
    K = 0 if fib is None else fib.shape[1]
    if K:
        fib = np.asarray(fib, np.float64)
        fib_w = np.clip(np.asarray(fib_w, np.float64), 0.0, 1.0)
        fib_act = np.clip(np.asarray(fib_act, np.float64), 0.0, 1.0)
        nrm = np.linalg.norm(fib, axis=2)
        fib_w = np.where(nrm > 0.5, fib_w, 0.0)
        fib = fib / np.maximum(nrm, 1e-300)[..., None]
    return K, fib, fib_w, fib_act


def _solve_report(X, TV, TT, vol, steps, *, tol, max_iter, r_ref, n_split, method, lin, asm, material,
                  any_act, t_setup, t0) -> dict:
    """The solve's figures: convergence (the final residual against the overall load,
    what the tolerance applies to), inversions, displacement, solver and sizes."""
    n = len(TV)
    vols = tet_volumes(X, TT)
    final_rel = steps[-1]["rel_residual"]
    report = {
        "converged": bool(final_rel <= tol),
        "tolerance_rel_residual": tol,
        "max_iter_per_step": max_iter,
        "rel_residual": final_rel,
        "residual_ref_N": r_ref,
        "newton_iterations": int(sum(s["iterations"] for s in steps)),
        "load_steps": steps,
        "load_step_halvings": n_split,
        "n_inverted": int((vols <= 0).sum()),
        "min_J": float((vols / vol).min()),
        "max_displacement_m": float(np.linalg.norm(X - TV, axis=1).max()),
        "linear_solver": method,
        "cg_iterations": lin.cg_iterations,
        "n_free_dofs": int(asm.n),
        "n_tets": int(len(TT)),
        "n_nodes": int(n),
        "material": dataclasses.asdict(material),
        "any_activation": bool(any_act),
        "seconds": {"setup": round(t_setup, 3), "total": round(time.perf_counter() - t0, 3)},
    }
    return report


def _free_rows_times(Ke, TT, dD, free, asm):
    """``K[free, :] @ vec(dD)`` from element matrices (dD nonzero only on Dirichlet nodes)."""
    if not np.any(dD):
        return np.zeros(asm.n)
    de = dD[TT].reshape(-1, 12)
    fe = np.einsum("tij,tj->ti", Ke, de).reshape(-1, 3)
    f = np.zeros_like(dD)
    np.add.at(f, TT.ravel(), fe)
    return f[free].ravel()


def push_fibres(TV_ref, TV, TT, fib) -> np.ndarray:
    """Fibre directions given on the tets in a reference configuration (the template),
    carried to the tets' rest configuration ``TV`` (a morphed model with the same
    topology) by each tet's affine map ``F = Ds Dm^-1``: ``a' = F a / |F a|``.

    A fibre is a material direction: the volume morph moves the muscles with the flesh,
    so their fibres turn with it. Zero rows (no muscle) stay zero.

    Parameters
    ----------
    TV_ref, TV : (n, 3) the nodes in the reference and in the rest configuration
    TT : (t, 4); fib : (t, K, 3) unit fibres in the reference configuration

    Returns
    -------
    (t, K, 3) unit fibres in the rest configuration
    """
    TT = np.asarray(TT, np.int64)
    D0 = np.stack([TV_ref[TT[:, i]] - TV_ref[TT[:, 0]] for i in (1, 2, 3)], axis=2)
    D1 = np.stack([TV[TT[:, i]] - TV[TT[:, 0]] for i in (1, 2, 3)], axis=2)
    if not (np.abs(np.linalg.det(D0)) > 0).all():
        raise MeshError("degenerate reference tets: cannot carry the fibres")
    Fm = D1 @ np.linalg.inv(D0)
    f = np.einsum("tij,tkj->tki", Fm, np.asarray(fib, np.float64))
    n = np.linalg.norm(f, axis=2, keepdims=True)
    return np.where(n > 0, f / np.maximum(n, 1e-300), 0.0)


def tet_fibre_parameter(TV, TT, lattice, knots, *, spacing: float = 1e-3,
                        max_per_axis=(200, 60, 8), tree=None) -> np.ndarray:
    """Mean fibre parameter ``u`` (0 at the origin end, 1 at the insertion) of a B-spline
    muscle solid in each tet it occupies (``nan`` elsewhere): the solid sampled on a
    cell-centred ``(u, v, w)`` grid about ``spacing`` apart, the samples located in the
    tets, ``u`` averaged per tet.

    Parameters
    ----------
    TV : (n, 3); TT : (t, 4); lattice : (nu, nv, nw, 3) open control lattice; knots : its
    three knot vectors (``tasks.template.muscles.core.Muscle.open_lattice`` / ``knots``)

    Returns
    -------
    (t,) float64
    """
    from anatomorph.tasks.template.embed.core import locate_points
    from anatomorph.tasks.template.muscles import bspline

    L = np.asarray(lattice, np.float64)
    lens = [float(np.linalg.norm(np.diff(L, axis=a), axis=-1).sum(axis=a).max()) for a in range(3)]
    n = [int(np.clip(np.ceil(ln / spacing), 2, mx)) for ln, mx in zip(lens, max_per_axis)]
    u, v, w = ((np.arange(k) + 0.5) / k for k in n)
    Bu, Bv, Bw = (bspline.basis(knots[a], L.shape[a], t) for a, t in enumerate((u, v, w)))
    P = np.einsum("ai,bj,ck,ijkd->abcd", Bu, Bv, Bw, L, optimize=True).reshape(-1, 3)
    U = np.broadcast_to(u[:, None, None], n).ravel()
    tet = locate_points(TV, TT, P, tree=tree)
    ok = tet >= 0
    s = np.bincount(tet[ok], weights=U[ok], minlength=len(TT))
    c = np.bincount(tet[ok], minlength=len(TT))
    return np.where(c > 0, s / np.maximum(c, 1), np.nan)


def origin_anchor_nodes(TT, tet_u, u_max: float, *, tet_mirror=None) -> np.ndarray:
    """Nodes of the tets whose mean fibre parameter is below ``u_max`` (the muscle's
    origin end), plus those of their mirror tets when ``tet_mirror`` is given (so a
    mirrored pair of muscles anchors a mirrored node set). Returns sorted node ids."""
    TT = np.asarray(TT, np.int64)
    sel = np.flatnonzero(np.nan_to_num(tet_u, nan=np.inf) < u_max)
    if tet_mirror is not None and len(sel):
        sel = np.union1d(sel, np.asarray(tet_mirror, np.int64)[sel])
    return np.unique(TT[sel])


def displacement_at(TV, TT, U, P, *, k: int = 12):
    """Displacement ``U`` (n, 3) interpolated linearly at points ``P`` (p, 3) (the tet
    containing each point among the ``k`` nearest centroids, else the nearest one with
    clamped barycentrics). Returns (p, 3)."""
    from scipy.spatial import cKDTree

    C = TV[TT].mean(1)
    _, cand = cKDTree(C).query(P, k=min(k, len(TT)))
    cand = np.atleast_2d(cand)
    B = _bary_tets(TV, TT[cand], P)  # (p, k, 4)
    score = B.min(2)
    best = np.argmax(score, axis=1)
    b = np.clip(B[np.arange(len(P)), best], 0, None)
    b /= b.sum(1, keepdims=True)
    tt = TT[cand[np.arange(len(P)), best]]
    return np.einsum("pa,pai->pi", b, U[tt])


def _bary_tets(TV, T, P):
    """Barycentric coordinates (..., 4) of P (p, 3) in tets T (p, k, 4)."""
    A = TV[T]  # p k 4 3
    D = np.stack([A[..., 1, :] - A[..., 0, :], A[..., 2, :] - A[..., 0, :],
                  A[..., 3, :] - A[..., 0, :]], axis=-1)
    rhs = P[:, None, :] - A[..., 0, :]
    l = np.linalg.solve(D, rhs[..., None])[..., 0]
    return np.concatenate([1 - l.sum(-1, keepdims=True), l], axis=-1)
