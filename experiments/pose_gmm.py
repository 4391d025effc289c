"""An SMPLify-format GMM pose prior fitted to the data engine's pose sampler (for experiments).

SMPLify's prior (``gmm_08.pkl``: a mixture of Gaussians on the 69 body-pose axis-angle numbers,
learned from motion capture) cannot be had here. This one is learned from ``--num`` draws of
``nbf.data.PoseSampler`` (seed ``--seed``; no data set in this repository uses seed 900) by EM
with full covariances (k-means++ start, ``--reg`` added to each covariance's diagonal). It is
an optimistic prior: the test images' poses come from the same sampler (other seeds), where a
user's real images are not drawn from it, so it measures what a well-matched pose prior buys
the fitter, not what a user should fit with (``nbf.fit.load_gmm_prior`` reads SMPLify's file).

    PYTHONPATH=python python experiments/pose_gmm.py --out runs/pose_gmm_08.pkl
"""

from __future__ import annotations

import argparse
import pickle

import numpy as np

from nbf.data.pose_sampler import PoseSampler


def sample_poses(num: int, rng: np.random.Generator) -> np.ndarray:
    sampler = PoseSampler()
    return np.stack([sampler.sample(rng)[1] for _ in range(num)]).astype(np.float64)


def fit_gmm(X: np.ndarray, k: int, rng: np.random.Generator, reg: float, max_iter: int = 200,
            tol: float = 1e-5) -> dict:
    """EM for a full-covariance mixture; returns SMPLify's layout (means, covars, weights) and
    the mean log-likelihood reached."""
    n, d = X.shape
    centres = [rng.integers(n)]
    for _ in range(k - 1):  # k-means++: each next start far from the chosen ones
        dist = np.min(((X[:, None] - X[centres][None]) ** 2).sum(-1), 1)
        centres.append(rng.choice(n, p=dist / dist.sum()))
    mu = X[centres].copy()
    cov = np.stack([np.cov(X.T) + reg * np.eye(d)] * k)
    w = np.full(k, 1.0 / k)
    prev = -np.inf
    for _ in range(max_iter):
        L = np.linalg.cholesky(cov)
        logp = np.empty((n, k))
        for j in range(k):
            z = np.linalg.solve(L[j], (X - mu[j]).T)
            logp[:, j] = (np.log(w[j]) - 0.5 * (z ** 2).sum(0) - np.log(np.diag(L[j])).sum()
                          - 0.5 * d * np.log(2 * np.pi))
        top = logp.max(1, keepdims=True)
        ll = float((top[:, 0] + np.log(np.exp(logp - top).sum(1))).mean())
        r = np.exp(logp - top)
        r /= r.sum(1, keepdims=True)
        nk = r.sum(0)
        w = nk / n
        mu = (r.T @ X) / nk[:, None]
        for j in range(k):
            Xc = X - mu[j]
            cov[j] = (r[:, j, None] * Xc).T @ Xc / nk[j] + reg * np.eye(d)
        if ll - prev < tol:
            break
        prev = ll
    return {"means": mu, "covars": cov, "weights": w, "mean_log_likelihood": ll}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--num", type=int, default=20000)
    p.add_argument("--components", type=int, default=8)
    p.add_argument("--seed", type=int, default=900)
    p.add_argument("--reg", type=float, default=1e-4)
    p.add_argument("--out", required=True)
    a = p.parse_args()
    rng = np.random.default_rng(a.seed)  # the draws, then the k-means++ start
    gmm = fit_gmm(sample_poses(a.num, rng), a.components, rng, a.reg)
    with open(a.out, "wb") as fh:
        pickle.dump({k: gmm[k] for k in ("means", "covars", "weights")}, fh)
    print(f"wrote {a.out}: {a.components} components, weights {np.round(gmm['weights'], 3)}, "
          f"mean log-likelihood {gmm['mean_log_likelihood']:.3f}")


if __name__ == "__main__":
    main()
