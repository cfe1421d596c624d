"""SPD sparse solvers with a reusable, serialisable factorization.

Methods
-------
``"splu"``
    Direct: SuperLU (``scipy.sparse.linalg.splu``) with the symmetric minimum-degree
    ordering on ``A + A^T``, no pivoting (the matrix is SPD). The factors ``L``, ``U`` and
    the permutations are serialisable; a restored solver solves by two sparse triangular
    solves and never refactorizes ``A``: one call of SuperLU's own ``gstrs`` when scipy has it
    (as fast as the live solve; ``to_arrays(factor_format="gstrs")`` stores the factor in its
    layout so nothing is converted on restore), else ``spsolve_triangular`` (several times
    slower than the live SuperLU solve, but far cheaper than refactorizing; wrapping the
    restored ``L``, ``U`` in SuperLU objects again costs more than one such solve). Best for surface meshes and 2D grids (fill ~ n log n).
``"cg-amg"``
    Conjugate gradients preconditioned by a pyamg smoothed-aggregation hierarchy
    (optional dependency). Serialises only the matrix; the hierarchy is rebuilt lazily.
    Best for 3D grids, where a direct factor fills O(n^{4/3}).
``"cg-ilu"``
    Conjugate gradients preconditioned by an incomplete LU (``scipy.sparse.linalg.spilu``,
    SuperLU's ILUTP) — the scipy-only analogue of the paper's incomplete-Cholesky PCG.
    Its factors serialise like ``"splu"``'s. ILUTP is not symmetric and, on 3D Gibou
    grids, stalls CG for some drop tolerances while others work; if CG
    stalls the solve falls back to Jacobi-preconditioned CG (always SPD, slow).

The CG methods work on the Jacobi-scaled matrix ``D^-1/2 A D^-1/2`` (Gibou conditions put
entries up to ``1/theta_min`` on the diagonal; the scaling removes that from the
conditioning).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from anatomorph.tasks.errors import MeshError

METHODS = ("splu", "cg-amg", "cg-ilu")


#: seed of numpy's global generator while pyamg builds a hierarchy (:func:`seeded_sa_solver`)
AMG_SEED = 0


def seeded_sa_solver(A, **kw):
    """``pyamg.smoothed_aggregation_solver(A, **kw)`` with numpy's global generator seeded
    by :data:`AMG_SEED` (and the caller's state restored). pyamg's prolongation smoother
    estimates a spectral radius from a random start vector of that generator, so an
    unseeded hierarchy, and every CG solve it preconditions, differs in its last digits
    from run to run; seeded, the same matrix gives the same bytes."""
    import pyamg

    state = np.random.get_state()
    try:
        np.random.seed(AMG_SEED)
        return pyamg.smoothed_aggregation_solver(A, **kw)
    finally:
        np.random.set_state(state)


def csr_to_arrays(A, prefix: str) -> dict:
    A = sp.csr_matrix(A)
    return {f"{prefix}_data": A.data.astype(np.float64), f"{prefix}_indices": A.indices.astype(np.int64),
            f"{prefix}_indptr": A.indptr.astype(np.int64), f"{prefix}_shape": np.asarray(A.shape, np.int64)}


def csr_from_arrays(d: dict, prefix: str) -> sp.csr_matrix:
    return sp.csr_matrix((d[f"{prefix}_data"], d[f"{prefix}_indices"], d[f"{prefix}_indptr"]),
                         shape=tuple(int(s) for s in d[f"{prefix}_shape"]))


def gstrs_factor(L, U):
    """SuperLU's own factor layout for ``gstrs`` from ``L`` (unit lower) and ``U`` (upper):
    ``Ls`` = strict lower part of ``L`` with ``U``'s diagonal, ``Us`` = strict upper part
    of ``U``; both sorted CSC."""
    L, U = sp.csc_matrix(L), sp.csc_matrix(U)
    L.sort_indices()
    U.sort_indices()
    n = L.shape[0]
    first, last = L.indptr[:-1], U.indptr[1:] - 1
    cols = np.arange(n)
    if ((np.diff(L.indptr) > 0).all() and (np.diff(U.indptr) > 0).all()
            and (L.indices[first] == cols).all() and (U.indices[last] == cols).all()):
        # sorted CSC: L's diagonal is each column's first entry, U's its last
        d = L.data.copy()
        d[first] = U.data[last]
        Ls = sp.csc_matrix((d, L.indices, L.indptr), shape=L.shape)
        keep = np.ones(U.nnz, bool)
        keep[last] = False
        Us = sp.csc_matrix((U.data[keep], U.indices[keep], U.indptr - np.arange(n + 1)),
                           shape=U.shape)
    else:  # pragma: no cover - a factor with a structurally missing diagonal
        Ls = sp.csc_matrix(sp.tril(L, k=-1, format="csc") + sp.diags(U.diagonal(), format="csc"))
        Us = sp.csc_matrix(sp.triu(U, k=1, format="csc"))
        Ls.sort_indices()
        Us.sort_indices()
    return Ls, Us


def gstrs_unfactor(Ls, Us):
    """Inverse of :func:`gstrs_factor`: ``(L, U)`` csr."""
    dg = Ls.diagonal()
    L = sp.tril(Ls, k=-1, format="csr") + sp.eye(Ls.shape[0], format="csr")
    U = sp.csr_matrix(Us) + sp.diags(dg, format="csr")
    return sp.csr_matrix(L), sp.csr_matrix(U)


class SPDSolver:
    """Factorize an SPD matrix once; solve ``A x = b`` for many ``b``.

    Parameters
    ----------
    A : (n, n) sparse SPD matrix
    method : one of :data:`METHODS`
    rtol : relative residual for the CG methods
    """

    def __init__(self, A, *, method: str = "splu", rtol: float = 1e-12, drop_tol: float = 1e-2,
                 fill_factor: float = 10.0, factorize: bool = True):
        if method not in METHODS:
            raise MeshError(f"unknown solver method {method!r}; expected one of {METHODS}")
        self.A = sp.csr_matrix(A, dtype=np.float64)
        dg = self.A.diagonal()
        if self.A.shape[0] and not (dg > 0).all():
            raise MeshError("the Poisson matrix has a non-positive diagonal entry")
        self._d = 1.0 / np.sqrt(dg)
        self._As = None
        if method != "splu":
            D = sp.diags(self._d)
            self._As = (D @ self.A @ D).tocsr()
        self.method = method
        self.rtol = float(rtol)
        self.drop_tol = float(drop_tol)
        self.fill_factor = float(fill_factor)
        self._lu = None        # live SuperLU object (built in this process)
        self._tri = None       # (L csr, U csr, perm_r, perm_c) restored from arrays
        self._amg = None
        self.iterations = 0
        if factorize:
            self.factorize()

    # -- factorization ---------------------------------------------------------------
    def factorize(self):
        n = self.A.shape[0]
        if n == 0:
            return self
        if self.method == "splu":
            self._lu = sla.splu(self.A.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                                options=dict(SymmetricMode=True))
        elif self.method == "cg-ilu":
            self._lu = sla.spilu(self._As.tocsc(), drop_tol=self.drop_tol, fill_factor=self.fill_factor,
                                 permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                                 options=dict(SymmetricMode=True))
        else:
            try:
                import pyamg
            except ImportError as exc:  # pragma: no cover - depends on the environment
                raise MeshError("solver method 'cg-amg' needs pyamg (pip install pyamg)") from exc
            self._amg = seeded_sa_solver(self._As, symmetry="symmetric")
        return self

    @property
    def factor_nnz(self) -> int:
        """Stored non-zeros of the factor (L + U, or the AMG operators)."""
        if self._lu is not None:
            return int(self._lu.L.nnz + self._lu.U.nnz)
        if self._tri is not None:
            return int(self._tri[0].nnz + self._tri[1].nnz)
        if self._amg is not None:
            return int(sum(lv.A.nnz + (lv.P.nnz if hasattr(lv, "P") else 0) for lv in self._amg.levels))
        return 0

    @property
    def factor_bytes(self) -> int:
        """Approximate memory of the factor (12 bytes per non-zero: value + index)."""
        return 12 * self.factor_nnz

    # -- application -----------------------------------------------------------------
    def _apply_factor(self, b):
        """Apply the (complete or incomplete) LU inverse to ``b : (n, k)``."""
        if self._lu is None and self._tri is None and self._amg is None:
            self.factorize()
        if self._lu is not None:
            return self._lu.solve(np.ascontiguousarray(b))
        if self._tri is not None:
            L, U, pr, pc = self._tri
            pb = np.empty_like(b)
            pb[pr] = b
            z = self._gstrs_solve(pb)
            if z is None:
                if getattr(self, "_tri_gstrs", False):
                    L, U = gstrs_unfactor(L, U)
                y = sla.spsolve_triangular(L, pb, lower=True, unit_diagonal=True)
                z = sla.spsolve_triangular(U, y, lower=False)
            return z[pc]
        raise AssertionError("no LU factor")

    def _gstrs_solve(self, pb):
        """Both triangular solves of a restored factor in one call of SuperLU's ``gstrs``
        (what ``spsolve_triangular`` calls, without its per-call copies, diagonal edits and
        index casts, which dominate for a large 3D grid factor). ``gstrs`` takes the factor as SuperLU stores it: the diagonal of
        ``U`` on ``L``'s diagonal (``L`` unit lower), ``U`` strictly upper. Returns ``None``
        when this scipy has no such entry point (then the caller uses spsolve_triangular)."""
        if getattr(self, "_gs", None) is None:
            try:
                from scipy.sparse.linalg._dsolve import _superlu
            except ImportError:  # pragma: no cover - depends on scipy internals
                self._gs = False
                return None
            if getattr(self, "_tri_gstrs", False):
                Ls, Us = self._tri[0], self._tri[1]
            else:
                Ls, Us = gstrs_factor(self._tri[0], self._tri[1])
            self._gs = (_superlu, Ls, np.asarray(Ls.indices, np.intc), np.asarray(Ls.indptr, np.intc),
                        Us, np.asarray(Us.indices, np.intc), np.asarray(Us.indptr, np.intc))
        if self._gs is False:
            return None
        slu, Ls, Li, Lp, Us, Ui, Up = self._gs
        n = Ls.shape[0]
        try:
            x, info = slu.gstrs("N", n, Ls.nnz, Ls.data, Li, Lp, n, Us.nnz, Us.data, Ui, Up,
                                np.array(pb, dtype=np.float64, order="F"))
        except Exception:  # pragma: no cover - a changed private signature
            self._gs = False
            return None
        if info:
            raise MeshError("the restored factor is singular")
        return x

    def solve(self, b: np.ndarray) -> np.ndarray:
        """Solve ``A x = b``; ``b : (n,)`` or ``(n, k)``; returns the same shape."""
        b = np.asarray(b, dtype=np.float64)
        one = b.ndim == 1
        B = b[:, None] if one else b
        if self.A.shape[0] == 0:
            return np.zeros_like(b)
        if self.method == "splu":
            X = self._apply_factor(B)
        else:
            if self.method == "cg-amg":
                if self._amg is None:
                    self.factorize()
                M = self._amg.aspreconditioner(cycle="V")
            else:
                if self._lu is None and self._tri is None:
                    self.factorize()
                M = sla.LinearOperator(self.A.shape, matvec=lambda r: self._apply_factor(r.reshape(-1, 1))[:, 0])
            X = np.zeros_like(B)
            self.iterations = 0
            Bs = B * self._d[:, None]
            for k in range(B.shape[1]):
                x, info, its = self._cg(Bs[:, k], M, maxiter=1000)
                if info != 0:   # a non-SPD (ILU) preconditioner can stall CG: Jacobi instead
                    x, info, its2 = self._cg(Bs[:, k], None, maxiter=20000)
                    its += its2
                if info != 0:
                    raise MeshError(f"conjugate gradients did not converge (info={info})")
                X[:, k] = x * self._d
                self.iterations += its
        return X[:, 0] if one else X

    def _cg(self, b, M, maxiter):
        count = [0]

        def cb(_xk):
            count[0] += 1
        x, info = sla.cg(self._As, b, M=M, rtol=self.rtol, atol=0.0, maxiter=maxiter, callback=cb)
        return x, info, count[0]

    # -- serialisation ---------------------------------------------------------------
    def to_arrays(self, prefix: str = "K", factor_format: str = "csr") -> dict:
        """``{name: array}``: the matrix, and for ``splu``/``cg-ilu`` the factors.

        ``factor_format="gstrs"`` stores the factor in SuperLU's solve layout
        (:func:`gstrs_factor`, CSC, int32 indices): a restored solver then solves with no
        conversion at all (3D grids: the conversion costs ~10x the solve itself).
        """
        d = csr_to_arrays(self.A, prefix)
        d[f"{prefix}_method"] = np.array(self.method)
        d[f"{prefix}_params"] = np.array([self.rtol, self.drop_tol, self.fill_factor])
        tri = None
        if self._lu is not None:
            tri = (self._lu.L, self._lu.U, self._lu.perm_r, self._lu.perm_c)
        elif self._tri is not None:
            tri = self._tri
            if getattr(self, "_tri_gstrs", False):
                if factor_format == "gstrs":
                    tri = None
                    self._put_gstrs(d, prefix, self._tri)
                else:
                    tri = gstrs_unfactor(self._tri[0], self._tri[1]) + tuple(self._tri[2:])
        if tri is not None and factor_format == "gstrs":
            Ls, Us = gstrs_factor(tri[0], tri[1])
            self._put_gstrs(d, prefix, (Ls, Us, tri[2], tri[3]))
        elif tri is not None:
            d.update(csr_to_arrays(tri[0], f"{prefix}_L"))
            d.update(csr_to_arrays(tri[1], f"{prefix}_U"))
            d[f"{prefix}_perm_r"] = np.asarray(tri[2], np.int64)
            d[f"{prefix}_perm_c"] = np.asarray(tri[3], np.int64)
        return d

    @staticmethod
    def _put_gstrs(d, prefix, tri):
        for key, M in (("Gl", tri[0]), ("Gu", tri[1])):
            d[f"{prefix}_{key}_data"] = np.asarray(M.data, np.float64)
            d[f"{prefix}_{key}_indices"] = np.asarray(M.indices, np.int32)
            d[f"{prefix}_{key}_indptr"] = np.asarray(M.indptr, np.int32)
        d[f"{prefix}_G_n"] = np.array([tri[0].shape[0]], np.int64)
        d[f"{prefix}_perm_r"] = np.asarray(tri[2], np.int64)
        d[f"{prefix}_perm_c"] = np.asarray(tri[3], np.int64)

    @classmethod
    def from_arrays(cls, d: dict, prefix: str = "K") -> "SPDSolver":
        rtol, drop_tol, fill = (float(x) for x in d[f"{prefix}_params"])
        method = str(np.asarray(d[f"{prefix}_method"]).reshape(-1)[0])  # the store writes 0-d as (1,)
        s = cls(csr_from_arrays(d, prefix), method=method, rtol=rtol,
                drop_tol=drop_tol, fill_factor=fill, factorize=False)
        if f"{prefix}_L_data" in d:
            s._tri = (csr_from_arrays(d, f"{prefix}_L"), csr_from_arrays(d, f"{prefix}_U"),
                      np.asarray(d[f"{prefix}_perm_r"]), np.asarray(d[f"{prefix}_perm_c"]))
        elif f"{prefix}_Gl_data" in d:
            n = int(np.asarray(d[f"{prefix}_G_n"]).reshape(-1)[0])
            Ls, Us = (sp.csc_matrix((d[f"{prefix}_{k}_data"], d[f"{prefix}_{k}_indices"],
                                     d[f"{prefix}_{k}_indptr"]), shape=(n, n)) for k in ("Gl", "Gu"))
            s._tri = (Ls, Us, np.asarray(d[f"{prefix}_perm_r"]), np.asarray(d[f"{prefix}_perm_c"]))
            s._tri_gstrs = True
        return s
