"""Lexicographic optimality of an active set whose region has rows that vanish identically.

Degeneracy is resolved by a lexicographic perturbation of the right-hand side,
``E_i -> E_i + eps^(i+1)`` (the classic lexicographic rule of Jones & Morari, 2006): rows that
vanish identically on a region (weakly active constraints, several active sets with one law)
then have a definite sign, so at most one of the candidate active sets survives at each point
and full-dimensional regions cannot overlap.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import lapack

from tiltgen.explicit.solver.ldp import LDPForm

_NO_FACTOR = np.zeros((0, 0))  # the Cholesky factor of the empty active set


def wrong_sign_rows(
    ldp: LDPForm,
    act: np.ndarray,
    MMA: np.ndarray | None,
    weak: np.ndarray,
    index: np.ndarray,
    tol: float,
) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """The weakly active rows with a negative slack under the perturbation, as the primal
    constraints to add and the active ones to drop (both empty if the set is lex-optimal).

    ``weak`` are raw rows of the candidate with active LDP rows ``act`` (``M_A M_A' = MMA``,
    None if empty) that vanish with a zero right-hand side: row ``i`` is primal, constraint
    ``index[i]``, for ``i < m - k``, else dual. ``tol`` is the size below which a perturbation
    coefficient counts as zero.
    """
    n_primal = ldp.m - act.size
    chol = _NO_FACTOR if MMA is None else _cholesky(MMA)
    wrong = [
        i
        for i in weak.tolist()
        if not _lex_positive(_eps_coefficients(ldp, i < n_primal, index[i], act, chol), tol)
    ]
    return (
        tuple(int(index[i]) for i in wrong if i < n_primal),
        tuple(int(index[i]) for i in wrong if i >= n_primal),
    )


def _eps_coefficients(
    ldp: LDPForm, primal: bool, index: int, act: np.ndarray, chol: np.ndarray
) -> dict[int, float]:
    """Coefficients of ``eps^(j+1)`` in the slack of a vanishing row (LDP row j -> coef)."""
    if primal:
        # slack_i = E_i - MM_iA (MM_AA)^-1 E_A, perturbed in E_i and E_A
        y = _cho_solve(chol, ldp.MM[act, index])
        coef = {int(j): -float(v) for j, v in zip(act, y, strict=True)}
        coef[int(index)] = 1.0
        return coef
    # lambda_j = -[(MM_AA)^-1 E_A]_j
    pos = int(np.flatnonzero(act == index)[0])
    e = np.zeros(act.size)
    e[pos] = 1.0
    row = _cho_solve(chol, e)
    return {int(j): -float(v) for j, v in zip(act, row, strict=True)}


def _lex_positive(coef: dict[int, float], tol: float) -> bool:
    """Whether ``sum_j coef[j] eps^(j+1)`` is positive for all small enough ``eps > 0``."""
    for j in sorted(coef):
        if abs(coef[j]) > tol:
            return coef[j] > 0
    return True


def _cholesky(S: np.ndarray) -> np.ndarray:
    """The lower Cholesky factor of ``S`` (LAPACK's potrf directly: ``np.linalg.cholesky``'s
    wrapper costs more than the factorisation of these small matrices)."""
    L, info = lapack.dpotrf(S, lower=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"potrf failed (info {info})")
    return L


def _cho_solve(chol: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """``(L L')^-1 rhs`` for the lower Cholesky factor ``L``: LAPACK's potrs directly, as
    ``scipy.linalg.cho_solve`` does after input checks that cost more than the solve here."""
    if chol.shape[0] == 0:  # empty active set; potrs rejects empty arrays
        return np.zeros_like(rhs, dtype=float)
    x, info = lapack.dpotrs(chol, rhs, lower=1)
    if info != 0:
        raise ValueError(f"potrs failed (info {info})")
    return x
