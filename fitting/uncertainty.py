"""Parameter covariance on the constraint manifold, and the constrained Cramér-Rao bound.

With the data Jacobian J and the constraint Jacobian C, both in tangent coordinates, and a basis Z
of C's null space, ``Σ = σ² Z (Zᵀ JᵀJ Z)⁻¹ Zᵀ``. At the fitted parameters with σ² from the
residuals this is the estimate's covariance; at the true parameters with the true noise it is the
constrained Cramér-Rao bound (no unbiased estimator does better).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from .solver import Problem

__all__ = ["tangent_covariance", "information_matrix"]


def information_matrix(problem: Problem) -> np.ndarray:
    """``JᵀJ`` (dof, dof) in tangent coordinates at the chart point (unnormalised, mm⁻² units)."""
    zero = np.zeros(problem.dof)
    _, _, blocks = problem.data_terms(zero, want_hessian=True)
    return 0.5 * problem.objective_scale * scipy.linalg.block_diag(*blocks)


def tangent_covariance(problem: Problem, sigma2: float) -> np.ndarray:
    """``σ² Z (Zᵀ JᵀJ Z)⁻¹ Zᵀ`` (dof, dof) at the chart point of ``problem``."""
    info = information_matrix(problem)
    _, cj = problem.constraint_terms(np.zeros(problem.dof))
    z = scipy.linalg.null_space(cj) if len(cj) else np.eye(problem.dof)
    reduced = z.T @ info @ z
    return sigma2 * z @ np.linalg.pinv(reduced, hermitian=True) @ z.T
