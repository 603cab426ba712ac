"""The problem's extra terms, which keep the batched fast path: pair constraints and a contact-force term.

**Pair constraints** (the published MATLAB implementation's ``emgRatioPairs`` / ``equalMuscles``):
``a_i = rho a_j`` (rho = 1: equal activations). Substituting ``a_i = rho a_j`` merges two columns:
the merged variable ``a_j`` has the constraint column ``cap_j MA_j + rho cap_i MA_i``, the cost
``(w_j + rho^2 w_i) a_j^2 + (q_j + rho q_i) a_j`` and the bounds ``[lb_j, ub_j] n
[lb_i / rho, ub_i / rho]``; the problem stays a diagonal QP and the Newton path solves it with a
per-problem matrix (``newton.solve_block(A=...)``). The pair then holds to round-off. Where the
two bound intervals do not meet (e.g. equal pairs whose EMG bands are further apart than two
tolerances) the tie wins: the merged variable is held at the midpoint of the two nearest bounds,
and ``info["pair_bound_conflicts"]`` counts those (sample, frame, pair) cases.

**Contact-force term** (Amiri and Bull 2022, FreeBody, eq. 1: ``sum (F/Fmax)^2 + alpha HCF/BW``,
here with the run's weighted activations): on the moment-matched manifold the reaction force of a
joint is affine in the muscle forces alone, ``F = c0 + Geff (cap a + p)`` with
``Geff = G_m - G_r MA^T`` and ``c0 = base + G_r M_ID`` (the reserves' actuation is what the
muscles leave of the ID moments), so

- form ``"squared"``: ``alpha |F|^2 / BW^2`` is a rank-3 quadratic. It enters the dual Newton
  method as three more rows with a "reserve" of weight ``alpha / BW^2``: exact, fast path. Where
  no idle muscle carries the force, those rows are three more coordinates of the trial
  (``problem.contact_as_coordinates``), so the compiled window solves the problem in one call.
- form ``"linear"``: ``alpha |F| / BW`` (the paper's) is not a QP (it is a second-order cone).
  It is solved by iterative linearisation: with ``u = F / |F|`` at the current solution the term
  is replaced by its gradient ``alpha / BW u . F`` (a linear cost on activations, fast path), and
  ``u`` is updated until it changes by less than ``LINEAR_TOL``. A fixed point satisfies the KKT
  conditions of the convex original problem (|F| is differentiable wherever F != 0, and joint
  contact forces never vanish in these problems), and the solution's dual residual is computed
  with the final ``u``, so ``is_optimal`` certifies the original problem.

The frame loops that use them are in ``frame.py``; both are checked against the qpsolvers path
(``backend="qp"``: explicit equality rows, a dense per-problem Hessian term, the same
linearisation) in ``tests/test_science.py``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import SolveError
from ..trial import PreparedTrial

#: the linear contact term's linearisation stops when the force direction u changes by less than
#: this (Newton path; the qpsolvers path, solved to ~1e-10, uses 1e-9), or after LINEAR_MAX rounds
LINEAR_TOL = 1e-11
LINEAR_MAX = 100


@dataclass(frozen=True)
class Ties:
    """``a[first[k]] = ratio[f, k] * a[second[k]]`` at frame f; a NaN ratio leaves pair k free there."""

    first: np.ndarray  # (k,) muscle indices
    second: np.ndarray  # (k,)
    ratio: np.ndarray  # (F, k), > 0 or NaN
    names: tuple[str, ...] = ()

    def check(self, trial: PreparedTrial) -> Ties:
        first, second = np.asarray(self.first, int), np.asarray(self.second, int)
        ratio = np.asarray(self.ratio, float)
        if first.shape != second.shape or ratio.shape != (trial.n_frames, first.size):
            raise SolveError(f"pair constraints: {first.size} pairs need ratios of shape ({trial.n_frames}, {first.size})")
        both = np.concatenate([first, second])
        if np.unique(both).size != both.size:
            raise SolveError("pair constraints: a muscle may appear in one pair only")
        if np.any(both < 0) or np.any(both >= trial.n_muscles):
            raise SolveError("pair constraints name muscles outside the trial")
        if np.any(ratio[np.isfinite(ratio)] <= 0) or np.any(np.isinf(ratio)):
            raise SolveError("pair ratios must be positive and finite (NaN: pair inactive at that frame)")
        return self

    def at(self, frame: int) -> list[tuple[int, int, float]]:
        r = np.asarray(self.ratio, float)[frame]
        return [(int(i), int(j), float(x)) for i, j, x in zip(self.first, self.second, r) if np.isfinite(x)]


@dataclass(frozen=True)
class ContactTerm:
    """``alpha |F_joint| / BW`` ("linear") or ``alpha |F_joint|^2 / BW^2`` ("squared") in the
    objective; ``joint`` is a name of ``trial.joints`` (e.g. ``hip_l``)."""

    joint: str
    form: str = "linear"
    alpha: float = 1.0

    def check(self, trial: PreparedTrial) -> ContactTerm:
        if self.joint not in trial.joints:
            raise SolveError(f"contact term: joint {self.joint!r} not mapped (joints: {', '.join(trial.joints)})")
        if self.form not in ("linear", "squared"):
            raise SolveError(f"contact term: form must be linear or squared, not {self.form!r}")
        if not (np.isfinite(self.alpha) and self.alpha >= 0):
            raise SolveError("contact term: alpha must be >= 0 and finite")
        return self

    def maps(self, trial: PreparedTrial) -> tuple[np.ndarray, np.ndarray]:
        """Geff (F, 3, M) newtons per newton of muscle force and c0 (F, 3) newtons: the joint's
        reaction force on the moment-matched manifold, ``c0 + Geff @ muscle forces``."""
        j = trial.joints.index(self.joint)
        M = trial.n_muscles
        G = trial.reaction_map[:, j, 3:]  # (F, 3, M + C)
        Gm, Gr = G[:, :, :M], G[:, :, M:]
        geff = Gm - np.einsum("fkc,fmc->fkm", Gr, trial.moment_arms)
        c0 = trial.reaction_base[:, j, 3:] + np.einsum("fkc,fc->fk", Gr, trial.id_moments)
        return geff, c0


@dataclass
class Merged:
    """One block's problem after merging pair columns (and adding the contact rows)."""

    keep: np.ndarray  # local indices of the block muscles that stay variables
    pairs: list[tuple[int, int, float]]  # (local i, position of j in keep, rho)
    A: np.ndarray | None  # (B, n', m') per-problem matrix, None: shared MA_ext with cap
    MA_ext: np.ndarray  # (n, m') moment arms (+ contact columns)
    cap: np.ndarray  # (B, n') when A is None
    h: np.ndarray
    lb: np.ndarray
    ub: np.ndarray
    conflicts: int = 0

    def merge_vector(self, v: np.ndarray) -> np.ndarray:
        """A per-muscle linear cost (B, n) in the merged variables: q_j + rho q_i."""
        out = v[:, self.keep].copy()
        for i, pj, rho in self.pairs:
            out[:, pj] += rho * v[:, i]
        return out

    def expand(self, a_red: np.ndarray, n: int) -> np.ndarray:
        a = np.empty((a_red.shape[0], n))
        a[:, self.keep] = a_red
        for i, pj, rho in self.pairs:
            a[:, i] = rho * a_red[:, pj]
        return a

    def products(self, lam: np.ndarray) -> np.ndarray:
        """A @ lam per problem (B, n')."""
        if self.A is None:
            return self.cap * (lam @ self.MA_ext[self.keep].T)
        return np.einsum("bnm,bm->bn", self.A, lam)


def merge_block(MA_ext: np.ndarray, cap: np.ndarray, h: np.ndarray, lb: np.ndarray, ub: np.ndarray,
                pairs_global: list[tuple[int, int, float]], ms: np.ndarray) -> Merged:
    """Merge the pair columns of one block (muscles ``ms``); pairs must lie inside one block."""
    if not pairs_global:  # the common case, every frame of every solve: nothing to merge
        return Merged(np.arange(ms.size), [], None, MA_ext, cap, h, lb, ub)
    local = {int(m): k for k, m in enumerate(ms)}
    pairs = []
    for i, j, rho in pairs_global:
        if (i in local) != (j in local):
            raise SolveError("a pair constraint joins muscles of different coordinate blocks")
        if i in local:
            pairs.append((local[i], local[j], rho))
    n = ms.size
    if not pairs:
        return Merged(np.arange(n), [], None, MA_ext, cap, h, lb, ub)
    firsts = {i for i, _, _ in pairs}
    keep = np.array([k for k in range(n) if k not in firsts])
    pos = {int(k): p for p, k in enumerate(keep)}
    full = cap[:, :, None] * MA_ext[None]
    A = full[:, keep].copy()
    h_red, lb_red, ub_red = h[:, keep].copy(), lb[:, keep].copy(), ub[:, keep].copy()
    out_pairs = []
    for i, j, rho in pairs:
        p = pos[j]
        A[:, p] += rho * full[:, i]
        h_red[:, p] += rho * rho * h[:, i]
        lb_red[:, p] = np.maximum(lb_red[:, p], lb[:, i] / rho)
        ub_red[:, p] = np.minimum(ub_red[:, p], ub[:, i] / rho)
        out_pairs.append((i, p, rho))
    bad = lb_red > ub_red
    conflicts = int(bad.sum())
    if conflicts:
        mid = 0.5 * (lb_red + ub_red)
        lb_red = np.where(bad, mid, lb_red)
        ub_red = np.where(bad, mid, ub_red)
    return Merged(keep, out_pairs, A, MA_ext, cap[:, keep], h_red, lb_red, ub_red, conflicts)


@dataclass
class FrameContact:
    """The contact term at one frame: Geff (3, M), c0 (3,), form, alpha, body weight (N)."""

    geff: np.ndarray
    c0: np.ndarray
    form: str
    alpha: float
    bw: float

    def force(self, cap, passive, a) -> np.ndarray:
        """(S, 3) reaction force of the joint for activations a (S, M)."""
        return self.c0[None] + (cap * a + passive) @ self.geff.T
