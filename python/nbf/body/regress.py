"""Fitting linear joint regressors from point sets (used by the template build and by NBV)."""

from __future__ import annotations

import numpy as np


def fit_joint_regressor(points: np.ndarray, joints: np.ndarray, neutral_points: np.ndarray,
                        neutral_joints: np.ndarray, num_candidates: int,
                        ridge_per_sample: float) -> np.ndarray:
    """Per joint: ridge least squares over the ``num_candidates`` points nearest to it (in the
    neutral body), with the weights constrained to sum to one so that the regressor commutes
    with translation. Weights may be negative.

    points [S, P, 3] and joints [S, J, 3] over S example bodies; neutral_points [P, 3],
    neutral_joints [J, 3] choose the candidates. → regressor [J, P].
    """
    S, P = points.shape[:2]
    J = joints.shape[1]
    lam = ridge_per_sample * S
    K = min(num_candidates, P)
    reg = np.zeros((J, P))
    for j in range(J):
        dist = np.linalg.norm(neutral_points - neutral_joints[j], axis=1)
        cand = np.argsort(dist, kind="stable")[:K]
        A = points[:, cand].transpose(0, 2, 1).reshape(S * 3, K)  # (body, xyz) x candidates
        b = joints[:, j].reshape(S * 3)
        # KKT system of  min |A r − b|² + λ|r|²  s.t.  Σ r = 1
        M = np.zeros((K + 1, K + 1))
        M[:K, :K] = A.T @ A + lam * np.eye(K)
        M[:K, K] = M[K, :K] = 1.0
        reg[j, cand] = np.linalg.solve(M, np.append(A.T @ b, 1.0))[:K]
    return reg
