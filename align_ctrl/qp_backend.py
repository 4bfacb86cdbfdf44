"""Solving the controller's QP (:class:`QPData`, one a tick): the backend of :func:`make_backend`.

* ``"osqp"`` — :class:`OsqpBackend`: one persistent, warm-started :class:`osqp.OSQP` workspace
  with a fixed sparsity pattern (P's dense upper triangle; A = [I; C], C dense), refilled in
  place each tick through index maps built once. On the releases in
  :data:`VERIFIED_OSQP_VERSIONS` the workspace's extension object (``OSQP._solver``) is called
  directly: what the public ``OSQP.update`` / ``OSQP.solve`` call, minus their Python wrappers.
  Elsewhere, or if a private call fails with a signature error, the public API: same data,
  same iterations, slower.
* ``"qpsolvers:<name>"`` — :class:`QpsolversBackend`: :func:`qpsolvers.solve_problem` on the
  same data (box rows as ``lb``/``ub``, the others as ``G x ≤ h``), for side-by-side checks.
"""

from __future__ import annotations

import inspect
import math
import warnings
from typing import Any, NamedTuple

import numpy as np
import osqp
import scipy.sparse as sp
from numpy.typing import NDArray

# Releases whose private extension calls were checked against the public API (same P, q, A,
# l, u handed over, same solutions bit for bit: tests/test_controller.py). Add a release only
# after running those tests on it.
VERIFIED_OSQP_VERSIONS = frozenset({"1.1.3"})
_OSQP_SOLVED = 1  # status_val of "solved" in every OSQP release (SolverStatus.OSQP_SOLVED)
_OSQP_INFTY_DEFAULT = 1e30  # OSQP's "infinite" bound, if the release does not export it


class QPData(NamedTuple):
    """``minimise ½ xᵀ H x + gᵀ x  subject to  lower ≤ [I; C] x ≤ upper`` (±inf: no bound),
    ``H`` symmetric (its upper triangle is read); read during ``solve`` only (buffers reused)."""

    H: NDArray[np.float64]
    g: NDArray[np.float64]
    C: NDArray[np.float64]
    lower: NDArray[np.float64]
    upper: NDArray[np.float64]

    @property
    def A(self) -> NDArray[np.float64]:
        """``[I; C]`` as a new dense array (for inspection; backends use C)."""
        return np.vstack([np.eye(self.H.shape[0]), self.C])


class QPSolution(NamedTuple):
    """``x`` (None if the solver gave none), ``status`` ``"solved"`` or the reason it is not,
    ``iterations`` (−1 if not reported), ``solve_time_s`` (NaN if not reported)."""

    x: NDArray[np.float64] | None
    status: str
    iterations: int
    solve_time_s: float


def osqp_fast_path_verified(version: str) -> bool:
    """Whether the private extension calls were verified on this osqp release."""
    return version in VERIFIED_OSQP_VERSIONS


def _osqp_settings(eps: float, max_iter: int, polishing: bool) -> dict[str, Any]:
    return {"eps_abs": eps, "eps_rel": eps, "max_iter": max_iter, "polishing": polishing}


def _failure(error: Exception) -> QPSolution:
    return QPSolution(None, f"QP solver exception: {type(error).__name__}: {error}", -1, math.nan)


def _csc_pattern(mask: NDArray[np.bool_]) -> tuple[NDArray, NDArray, NDArray]:
    """CSC ``(indices, indptr)`` of the entries of ``mask`` and, in CSC data order, the flat
    (row-major) index of each entry in a dense C-contiguous matrix of ``mask``'s shape."""
    cols, rows = np.nonzero(mask.T)  # column-major order = CSC data order
    indptr = np.concatenate([[0], np.cumsum(mask.sum(axis=0))])
    return rows, indptr, rows * mask.shape[1] + cols


class OsqpBackend:
    """One persistent OSQP workspace for QPs shaped like ``qp`` (module docstring): ``eps``
    absolute and relative tolerance, ``max_iter`` the iteration cap, ``osqp_version`` the
    release to decide the fast path on (default ``osqp.__version__``)."""

    def __init__(
        self,
        qp: QPData,
        *,
        eps: float,
        max_iter: int,
        polishing: bool,
        osqp_version: str | None = None,
    ) -> None:
        self.n, self.m = n, m = qp.H.shape[0], qp.H.shape[0] + qp.C.shape[0]
        P_rows, P_ptr, self._P_index = _csc_pattern(np.triu(np.ones((n, n), dtype=bool)))
        A = qp.A
        A_pattern = np.ones(A.shape, dtype=bool)
        A_pattern[:n] = np.eye(n, dtype=bool)
        A_rows, A_ptr, A_index = _csc_pattern(A_pattern)
        self._Px = np.take(qp.H, self._P_index)
        self._Ax = np.take(A, A_index)
        # Column j of A in CSC order is [1 (row j), C[:, j]]: C's values are this view's.
        self._Ax_C = self._Ax.reshape(n, m - n + 1)[:, 1:]
        if not np.array_equal(self._Ax_C, qp.C.T):
            raise AssertionError("OsqpBackend: unexpected CSC order of A = [I; C]")
        self._osqp = osqp.OSQP()
        self._osqp.setup(
            # Built from (data, indices, indptr): entries that are 0 now stay in the pattern.
            sp.csc_matrix((self._Px.copy(), P_rows, P_ptr), shape=(n, n)),
            np.array(qp.g, dtype=float),
            sp.csc_matrix((self._Ax.copy(), A_rows, A_ptr), shape=(m, n)),
            np.array(qp.lower, dtype=float),
            np.array(qp.upper, dtype=float),
            **_osqp_settings(eps, max_iter, polishing),
            verbose=False,
            warm_starting=True,
            check_termination=5,
        )
        try:
            self.infinity = float(self._osqp.constant("OSQP_INFTY"))
        except Exception:
            self.infinity = _OSQP_INFTY_DEFAULT
        self._lower, self._upper = np.empty(m), np.empty(m)  # clipped to ±infinity, as in update
        self._g = qp.g  # the linear term: referenced, not copied (load points it at each QP's)
        # The clip limits as arrays: cheaper in a ufunc than a float it must convert.
        self._neg_infinity, self._infinity = np.full(m, -self.infinity), np.full(m, self.infinity)
        self.osqp_version = osqp.__version__ if osqp_version is None else osqp_version
        ext = getattr(self._osqp, "_solver", None)
        private = ("update_data_vec", "update_data_mat", "solve")
        usable = ext is not None and all(callable(getattr(ext, f, None)) for f in private)
        self._ext = ext if usable and osqp_fast_path_verified(self.osqp_version) else None
        # Older public solve() has no raise_error; the 1.x one warns when it is not given.
        raise_error = "raise_error" in inspect.signature(self._osqp.solve).parameters
        self._solve_kwargs = {"raise_error": False} if raise_error else {}

    @property
    def fast_path(self) -> bool:
        """True while the private extension calls are in use."""
        return self._ext is not None

    def load(self, qp: QPData) -> None:
        """Copy ``qp`` (same shape and pattern) into the workspace's buffers, ``g`` by reference
        (not yet OSQP's)."""
        qp.H.take(self._P_index, out=self._Px)  # the method: no np.take wrapper
        self._Ax_C[...] = qp.C.T
        np.maximum(qp.lower, self._neg_infinity, out=self._lower)
        np.minimum(qp.upper, self._infinity, out=self._upper)
        self._g = qp.g

    def run(self) -> tuple[Any, NDArray[np.float64]]:
        """Hand the loaded buffers to OSQP and solve, warm-started: the compiled calls alone
        (``(info, x)``; raises on a solver error)."""
        ext = self._ext
        if ext is not None:
            try:
                # What OSQP.update calls, in its order, positionally in the verified
                # signatures (q, l, u) and (P_x, P_i, A_x, A_i); nonzero: an error code.
                code = ext.update_data_vec(self._g, self._lower, self._upper)
                code = code or ext.update_data_mat(self._Px, None, self._Ax, None)
            except (TypeError, AttributeError):  # other signatures: the public API
                self._ext = None
            else:
                if code:
                    raise RuntimeError(f"OSQP update failed with code {code}")
                ext.solve()  # its solution and info objects are its own (no copies)
                return ext.info, ext.solution.x
        self._osqp.update(Px=self._Px, Ax=self._Ax, q=self._g, l=self._lower, u=self._upper)
        result = self._osqp.solve(**self._solve_kwargs)
        return result.info, result.x

    def solve(self, qp: QPData) -> QPSolution:
        """:meth:`load` and :meth:`run`. Never raises: a solver error is a status."""
        try:
            self.load(qp)
            info, x = self.run()
        except Exception as error:
            return _failure(error)
        status = "solved" if info.status_val == _OSQP_SOLVED else f"QP {info.status}"
        return QPSolution(x, status, int(info.iter), float(info.solve_time))

    def reset_warm_start(self) -> None:
        """Start the next solve from zero (a failed solve must not seed the next one)."""
        self._osqp.warm_start(x=np.zeros(self.n), y=np.zeros(self.m))


class QpsolversBackend:
    """:func:`qpsolvers.solve_problem` with ``solver`` (installed), warm-started."""

    def __init__(self, solver: str, *, eps: float, max_iter: int, polishing: bool) -> None:
        import qpsolvers

        if solver not in qpsolvers.available_solvers:
            raise ValueError(
                f"ControllerSettings.backend: solver {solver!r} is not installed; available: "
                f"{', '.join(qpsolvers.available_solvers)}"
            )
        self.solver = solver
        self._sparse = solver in qpsolvers.sparse_solvers  # hand them CSC (no conversion warning)
        self._kwargs = _osqp_settings(eps, max_iter, polishing) if solver == "osqp" else {}
        self._x_prev: NDArray[np.float64] | None = None

    def solve(self, qp: QPData) -> QPSolution:
        """Solve ``qp``; never raises (a solver error is a status)."""
        import qpsolvers

        n = qp.H.shape[0]
        C, cl, cu = qp.C, qp.lower[n:], qp.upper[n:]
        fin_u, fin_l = np.isfinite(cu), np.isfinite(cl)
        H, G = qp.H.copy(), np.vstack([C[fin_u], -C[fin_l]])
        h = np.concatenate([cu[fin_u], -cl[fin_l]])
        if self._sparse:
            H, G = sp.csc_matrix(H), sp.csc_matrix(G)
        problem = qpsolvers.Problem(
            H, qp.g.copy(), G, h, lb=qp.lower[:n].copy(), ub=qp.upper[:n].copy()
        )
        initvals = self._x_prev if self._x_prev is not None else np.zeros(n)
        try:
            with warnings.catch_warnings():  # qpsolvers' OSQP wrapper: raise_error notice
                warnings.simplefilter("ignore", PendingDeprecationWarning)
                solution = qpsolvers.solve_problem(
                    problem, solver=self.solver, initvals=initvals, **self._kwargs
                )
        except Exception as error:
            return _failure(error)
        if not solution.found:
            return QPSolution(None, f"QP not solved by {self.solver}", -1, math.nan)
        self._x_prev = np.array(solution.x)
        solve_time = solution.solve_time if solution.solve_time is not None else math.nan
        return QPSolution(self._x_prev, "solved", -1, float(solve_time))

    def reset_warm_start(self) -> None:
        """Start the next solve from zero."""
        self._x_prev = None


def make_backend(
    name: str, qp: QPData, *, eps: float, max_iter: int, polishing: bool
) -> OsqpBackend | QpsolversBackend:
    """The backend ``name`` (``"osqp"`` or ``"qpsolvers:<solver>"``) for QPs shaped like ``qp``."""
    settings = {"eps": eps, "max_iter": max_iter, "polishing": polishing}
    if name == "osqp":
        return OsqpBackend(qp, **settings)
    if name.startswith("qpsolvers:"):
        return QpsolversBackend(name.split(":", 1)[1], **settings)
    raise ValueError(f'unknown QP backend {name!r}: "osqp" or "qpsolvers:<solver name>"')
