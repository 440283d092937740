"""Parameter covariance on the constraint manifold, and the constrained Cramér-Rao bound.

With the data Jacobian J and the constraint Jacobian C, both in tangent coordinates, and a basis Z
of C's null space, the constrained least-squares solution moves by ``δθ = −P Jᵀ δr`` for a change
``δr`` of the residuals, with ``P = Z (Zᵀ JᵀJ Z)⁺ Zᵀ``. For independent noise of variance σ² the
covariance is ``σ² P``: at the fitted parameters with σ² from the residuals this is the estimate's
covariance; at the true parameters with the true noise it is the constrained Cramér-Rao bound (no
unbiased estimator does better). Where each surface's noise has its own variance σ_s² and its
residuals are correlated (κ_s², :mod:`fitting.noise_correlation`), the covariance is the sandwich
``P (Σ_s κ_s² σ_s² J_sᵀJ_s) P``.
"""

from __future__ import annotations

import numpy as np

from .solver import Problem, block_diagonal

__all__ = ["information_blocks", "projection", "tangent_covariance", "sandwich_covariance"]


def information_blocks(problem: Problem) -> list[np.ndarray]:
    """``J_sᵀJ_s`` per surface (dof_s, dof_s) in tangent coordinates at the chart point
    (unnormalised, mm⁻² units)."""
    zero = np.zeros(problem.dof)
    _, _, blocks = problem.data_terms(zero, want_hessian=True)
    return [0.5 * problem.objective_scale * b for b in blocks]


def projection(problem: Problem, blocks: list[np.ndarray]) -> np.ndarray:
    """``P = Z (Zᵀ JᵀJ Z)⁺ Zᵀ`` (dof, dof) at the chart point of ``problem``, ``blocks`` its
    :func:`information_blocks`.

    The inverse is taken of the information scaled to a unit diagonal (Jacobi): a parameter's
    information can span sixteen decades from another's (a cone of half-angle 0.3° has its apex
    2 m from its points), where an unscaled pseudo-inverse drops the least informed direction as
    if it were none, and with it the half-angle's variance (a standard deviation 300 times too
    small). Directions the data leave undetermined stay so."""
    info = block_diagonal(blocks)
    _, cj = problem.constraint_terms(np.zeros(problem.dof))
    z = null_space(cj) if len(cj) else np.eye(problem.dof)
    reduced = z.T @ info @ z
    diag = np.diag(reduced)
    scale = np.where(diag > 0, 1.0 / np.sqrt(np.where(diag > 0, diag, 1.0)), 0.0)
    inverse = scale[:, None] * np.linalg.pinv(scale[:, None] * reduced * scale[None, :],
                                              hermitian=True) * scale[None, :]
    return z @ inverse @ z.T


def null_space(a: np.ndarray) -> np.ndarray:
    """An orthonormal basis (columns) of the null space of ``a`` (rows, cols): the right singular
    vectors past its numerical rank (singular values within ``max(a.shape)`` round-offs of the
    largest, as scipy.linalg.null_space, whose import ``fit`` does without)."""
    _, s, vh = np.linalg.svd(a, full_matrices=True)
    rank = int((s > s.max(initial=0.0) * np.finfo(float).eps * max(a.shape)).sum())
    return vh[rank:].T


def tangent_covariance(problem: Problem, sigma2: float) -> np.ndarray:
    """``σ² P``: independent noise of variance ``sigma2`` (mm²) on every point."""
    return sigma2 * projection(problem, information_blocks(problem))


def sandwich_covariance(proj: np.ndarray, blocks: list[np.ndarray],
                        variances: list[float]) -> np.ndarray:
    """``P (Σ_s v_s J_sᵀJ_s) P`` with ``v_s`` the noise variance of surface s's points times its
    correlation inflation κ_s² (mm²), ``proj`` = :func:`projection` and ``blocks`` the
    :func:`information_blocks` it was made from."""
    return proj @ block_diagonal([v * b for v, b in zip(variances, blocks)]) @ proj
