"""The general path: one QP per problem through qpsolvers (osqp by default, any backend).

It cross-checks the fast path, and serves objectives the fast path lacks (a non-diagonal
Hessian, such as a contact-force term: ``penalty``). It solves the whole frame at once, without the block
decomposition the fast path relies on, so agreement between the two also checks that split.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

#: tight settings: the cross-check asks for 1e-5 in activation and 1e-6 N.m in moments
SOLVER_SETTINGS = {
    "osqp": {"eps_abs": 1e-10, "eps_rel": 1e-10, "max_iter": 200_000, "polishing": True, "verbose": False},
    "clarabel": {"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12},
}


class QPSolverError(RuntimeError):
    """A QP backend failed or is not installed."""


@dataclass
class FrameQP:
    a: np.ndarray  # (B, M)
    r: np.ndarray  # (B, C)
    lam: np.ndarray  # (B, C) multipliers of the moment constraints (sign: H x = A^T lam + bounds)


def available_solvers() -> list[str]:
    import qpsolvers  # loaded with the first QP: the batched Newton path and `import mcmc_coord` need neither it nor scipy

    return list(qpsolvers.available_solvers)


def solve_frame(MA: np.ndarray, cap: np.ndarray, passive: np.ndarray, moments: np.ndarray,
                ha: np.ndarray, hr: np.ndarray, s: np.ndarray, lb: np.ndarray, ub: np.ndarray,
                solver: str = "osqp", qa: np.ndarray | None = None,
                extra: tuple[np.ndarray, np.ndarray] | None = None,
                equality: tuple[np.ndarray, np.ndarray] | None = None) -> FrameQP:
    """B full-frame problems: MA (M, C); cap, passive, ha, lb, ub (B, M); moments (C,) or (B, C).

    Optional ``qa`` (B, M) is a linear cost term on the activations; optional ``extra`` = (P, q)
    adds ``1/2 x'Px + q'x`` over x = (activations, reserve controls): P (M + C, M + C) or one per
    problem (B, M + C, M + C), q (M + C,) or (B, M + C). Optional ``equality`` = (E, e) adds the
    rows ``E x = e`` (E (k, M + C), e (k,)), e.g. pair constraints ``a_i - rho a_j = 0``; ``lam``
    keeps the multipliers of the moment rows only.
    """
    import qpsolvers
    import scipy.sparse as sp

    if solver not in qpsolvers.available_solvers:
        raise QPSolverError(f"QP solver '{solver}' is not installed (available: {', '.join(available_solvers())})")
    B, M = cap.shape
    C = MA.shape[1]
    moments = np.broadcast_to(moments, (B, C))
    qa = np.broadcast_to(0.0 if qa is None else qa, (B, M))
    settings = SOLVER_SETTINGS.get(solver, {})
    a = np.zeros((B, M))
    r = np.zeros((B, C))
    lam = np.zeros((B, C))
    reserve_block = sp.diags(s)
    for k in range(B):
        A = sp.hstack([sp.csc_matrix(MA.T * cap[k]), reserve_block], format="csc")
        P = sp.diags(np.concatenate([ha[k], hr]), format="csc")
        q = np.concatenate([qa[k], np.zeros(C)])
        if extra is not None:
            P = sp.csc_matrix(P + (extra[0][k] if np.ndim(extra[0]) == 3 else extra[0]))
            q = q + np.broadcast_to(extra[1], (B, M + C))[k]
        b = moments[k] - passive[k] @ MA
        if equality is not None:
            A = sp.vstack([A, sp.csc_matrix(equality[0])], format="csc")
            b = np.concatenate([b, equality[1]])
        lower = np.concatenate([lb[k], np.full(C, -np.inf)])
        upper = np.concatenate([ub[k], np.full(C, np.inf)])
        problem = qpsolvers.Problem(P, q, None, None, A, b, lower, upper)
        with warnings.catch_warnings():  # osqp 1.x announces a future default of raise_error
            warnings.simplefilter("ignore", PendingDeprecationWarning)
            sol = qpsolvers.solve_problem(problem, solver=solver, **settings)
        if not sol.found:
            raise QPSolverError(f"{solver} found no solution for problem {k}")
        a[k], r[k] = sol.x[:M], sol.x[M:]
        # qpsolvers' Lagrangian is 1/2 x'Px + y'(Ax - b): our lam (H x = A^T lam) is -y
        lam[k] = -sol.y[:C]
    return FrameQP(np.clip(a, lb, ub), r, lam)
