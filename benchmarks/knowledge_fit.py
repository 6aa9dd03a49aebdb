"""Benchmark of the knowledge space (``legion.knowledge.DPMM``) against scikit-learn.

Cases:
  (a) 3,000 latents x 10 dims from 10 tasks (the authors' refit size): a fit from scratch
      and a warm-started refit on a new sample of the same tasks;
  (b) 100,000 latents x 10 dims from 10 tasks;
  (c) 15,000 points x 8 dims from 10 Gaussian clusters.
Each case also runs scikit-learn's BayesianGaussianMixture (30 components, Dirichlet-process
prior) with diagonal and with full covariances. Wall times are the minimum over --repeats
runs; ARI is against the generating labels; "ELBO/pt" is eq. (10) under our prior, for
scikit-learn evaluated at its responsibilities. A last table times the core kernel (local
step and summaries) in NumPy and in PyTorch (float64, CPU).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/knowledge_fit.py
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np

from legion.knowledge import DPMM, adjusted_rand_index
from legion.knowledge.stick import sorted_rank
from legion.knowledge.suffstats import summarize
from legion.knowledge.vb import elbo, global_step


def task_latents(n: int, dim: int, n_tasks: int, seed: int, sample: int = 0) -> tuple:
    """Latents of ``n_tasks`` tasks: task means ~ N(0, I), per-dimension spreads
    U(0.05, 0.2); ``sample`` draws a new sample of the same tasks."""
    rng = np.random.default_rng(seed)
    centers = rng.normal(size=(n_tasks, dim))
    stds = rng.uniform(0.05, 0.2, size=(n_tasks, dim))
    draw = np.random.default_rng([seed, sample])
    labels = draw.integers(0, n_tasks, size=n)
    return centers[labels] + stds[labels] * draw.standard_normal((n, dim)), labels


def blobs(n: int, dim: int, k: int, seed: int) -> tuple:
    """``k`` Gaussian clusters: centers uniform in [-10, 10]^dim, spreads U(0.5, 1.5)."""
    rng = np.random.default_rng(seed)
    centers = rng.uniform(-10, 10, size=(k, dim))
    stds = rng.uniform(0.5, 1.5, size=(k, dim))
    labels = rng.integers(0, k, size=n)
    return centers[labels] + stds[labels] * rng.standard_normal((n, dim)), labels


def objective(model: DPMM, X: np.ndarray, R: np.ndarray) -> float:
    """Eq. (10) per point under ``model``'s prior at responsibilities R, globals optimal."""
    st = model.state
    R = R[:, R.sum(0) > 1e-8]
    s = summarize(X - st.origin, R, model.obs.second_moment)
    g = global_step(model.obs, st.prior, model.config.alpha, s, sorted_rank(s.N))
    value = elbo(model.obs, st.prior, model.config.alpha, model.obs.prior_cumulant(st.prior), s, g)
    return value / X.shape[0]


def timed(fn: Callable[[], Any], repeats: int) -> tuple[float, Any]:
    best, out = float("inf"), None
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - start)
    return best, out


def run_case(name: str, X, y, repeats: int, sklearn: bool, warm: tuple | None) -> list[dict]:
    rows = []
    t, model = timed(lambda: DPMM().fit(X), repeats)
    rows.append(
        {
            "case": name,
            "method": "ours (scratch)",
            "seconds": t,
            "K": model.n_components,
            "ARI": adjusted_rand_index(y, model.predict(X)),
            "ELBO/pt": model.elbo() / X.shape[0],
        }
    )
    if warm is not None:
        X2, y2 = warm

        def refit() -> DPMM:
            m = DPMM().fit(X)
            start = time.perf_counter()
            m.partial_fit(X2, batch=0)  # replaces the previous sample's summary
            m.refit_seconds = time.perf_counter() - start  # type: ignore[attr-defined]
            return m

        runs = [refit() for _ in range(repeats)]
        best = min(runs, key=lambda m: m.refit_seconds)  # type: ignore[attr-defined]
        rows.append(
            {
                "case": name,
                "method": "ours (warm refit)",
                "seconds": best.refit_seconds,  # type: ignore[attr-defined]
                "K": best.n_components,
                "ARI": adjusted_rand_index(y2, best.predict(X2)),
                "ELBO/pt": best.elbo() / X2.shape[0],
            }
        )
    if sklearn:
        from sklearn.mixture import BayesianGaussianMixture

        for cov in ("diag", "full"):

            def sk_fit(cov: str = cov) -> Any:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    return BayesianGaussianMixture(
                        n_components=30,
                        covariance_type=cov,
                        weight_concentration_prior_type="dirichlet_process",
                        max_iter=500,
                        random_state=0,
                    ).fit(X)

            t, sk = timed(sk_fit, 1 if X.shape[0] > 50_000 else repeats)
            R = sk.predict_proba(X)
            rows.append(
                {
                    "case": name,
                    "method": f"sklearn {cov}",
                    "seconds": t,
                    "K": int((R.sum(0) >= 1.0).sum()),
                    "ARI": adjusted_rand_index(y, sk.predict(X)),
                    "ELBO/pt": objective(model, X, R),
                }
            )
    return rows


def kernel_times(repeats: int) -> list[dict]:
    """The local step (expected log-likelihood, softmax, entropy) and the summaries."""
    import torch

    def np_kernel(X, W, WM, c):
        L = (X * X) @ (-0.5 * W.T) + X @ WM.T + c
        L -= L.max(1, keepdims=True)
        R = np.exp(L)
        s = R.sum(1, keepdims=True)
        R /= s
        H = np.log(s).sum() - np.einsum("nk,nk->", R, L)
        return R.sum(0), R.T @ X, R.T @ (X * X), H

    def torch_kernel(X, W, WM, c):
        L = (X * X) @ (-0.5 * W.T) + X @ WM.T + c
        R = torch.softmax(L, 1)
        H = -torch.special.xlogy(R, R).sum()
        return R.sum(0), R.T @ X, R.T @ (X * X), H

    rows = []
    for n, dim, k in [(3000, 10, 10), (15000, 8, 10), (100000, 10, 30)]:
        rng = np.random.default_rng(0)
        args = (rng.normal(size=(n, dim)), rng.random((k, dim)) + 0.5)
        args = (*args, rng.normal(size=(k, dim)), rng.normal(size=k))
        targs = tuple(torch.from_numpy(a) for a in args)
        reps = max(3, repeats * (200 if n < 10000 else 10))
        for name, fn, a in [("numpy", np_kernel, args), ("torch", torch_kernel, targs)]:
            fn(*a)
            start = time.perf_counter()
            for _ in range(reps):
                fn(*a)
            rows.append(
                {
                    "shape": f"{n}x{dim}, K={k}",
                    "backend": name,
                    "ms": 1e3 * (time.perf_counter() - start) / reps,
                }
            )
    return rows


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def table(rows: list[dict], cols: list[str]) -> str:
    def fmt(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.3f}" if abs(v) < 1000 else f"{v:.1f}"
        return str(v)

    cells = [[fmt(r[c]) for c in cols] for r in rows]
    widths = [max(len(c), *(len(x[i]) for x in cells)) for i, c in enumerate(cols)]
    line = "| " + " | ".join(c.ljust(w) for c, w in zip(cols, widths, strict=True)) + " |"
    sep = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
    body = [
        "| " + " | ".join(x.ljust(w) for x, w in zip(r, widths, strict=True)) + " |" for r in cells
    ]
    return "\n".join([line, sep, *body])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=3, help="runs per timing (minimum kept)")
    parser.add_argument("--cases", default="a,b,c", help="comma-separated subset of a,b,c")
    parser.add_argument("--no-sklearn", action="store_true", help="skip scikit-learn")
    parser.add_argument("--no-kernel", action="store_true", help="skip the NumPy/torch kernel")
    args = parser.parse_args(argv)
    cases = set(args.cases.split(","))
    rows: list[dict] = []
    if "a" in cases:
        X, y = task_latents(3000, 10, 10, seed=0)
        warm = task_latents(3000, 10, 10, seed=0, sample=1)
        rows += run_case("(a) 3000x10, 10 tasks", X, y, args.repeats, not args.no_sklearn, warm)
    if "b" in cases:
        X, y = task_latents(100_000, 10, 10, seed=1)
        warm = task_latents(100_000, 10, 10, seed=1, sample=1)
        rows += run_case("(b) 100000x10, 10 tasks", X, y, args.repeats, not args.no_sklearn, warm)
    if "c" in cases:
        X, y = blobs(15_000, 8, 10, seed=2)
        rows += run_case("(c) 15000x8, 10 clusters", X, y, args.repeats, not args.no_sklearn, None)
    threads = os.environ.get("OMP_NUM_THREADS", "unset")
    print(
        f"# knowledge_fit: {cpu_model()}, {os.cpu_count()} "
        f"CPUs, OMP_NUM_THREADS={threads}, numpy {np.__version__}, "
        f"{time.strftime('%Y-%m-%d %H:%M %Z')}"
    )
    print(table(rows, ["case", "method", "seconds", "K", "ARI", "ELBO/pt"]))
    if not args.no_kernel:
        print()
        print(table(kernel_times(args.repeats), ["shape", "backend", "ms"]))
    print()
    print(
        "reproduce: OMP_NUM_THREADS="
        + threads
        + " "
        + " ".join(
            [
                sys.executable.replace(os.getcwd() + "/", ""),
                "benchmarks/knowledge_fit.py",
                *(argv or sys.argv[1:]),
            ]
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
