"""Benchmark of the stable field: the cost of f_hat against the nominal f alone, and of a
dopri5 solve (with its number of function evaluations).

Run: ``python benchmarks/bench_dynamics.py`` (one torch thread, float32 and
float64). Figures are medians over repeats; compare the ratios, which are measured in one run.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from stablenode_policy import MLP, ConvexLyapunov, ProductLyapunov, StableDynamics, StableNODE


def _median_ms(fn, repeats: int) -> float:
    fn()  # warm-up
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(samples)


def _dynamics(dim: int, attractors: int, seed: int = 0) -> StableDynamics:
    torch.manual_seed(seed)
    nominal = MLP(dim, dim, (64, 64))
    if attractors == 1:
        V = ConvexLyapunov(dim, torch.zeros(dim))
    else:
        V = ProductLyapunov([ConvexLyapunov(dim, c) for c in torch.randn(attractors, dim)])
    return StableDynamics(nominal, V, alpha=1.0, eps=1e-4, s=10.0)


def _time_evaluation(dyn: StableDynamics, x: torch.Tensor, repeats: int):
    """Milliseconds of: the nominal f, f_hat (no graph), and f_hat with a backward pass."""
    with torch.no_grad():
        t_f = _median_ms(lambda: dyn.nominal(x), repeats)
        with dyn.lyapunov.cached():
            t_fh = _median_ms(lambda: dyn(0.0, x), repeats)

    def train_step():
        with dyn.lyapunov.cached():
            dyn(0.0, x).square().sum().backward()

    return t_f, t_fh, _median_ms(train_step, repeats)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--trajectories", type=int, default=100)
    args = p.parse_args(argv)
    torch.set_num_threads(1)

    print(f"one evaluation, batch {args.batch}, 1 thread (median of {args.repeats})")
    print(
        f"{'dtype':8} {'d':>2} {'K':>2} {'f ms':>8} {'f_hat ms':>9} {'ratio':>6} "
        f"{'f_hat+grad ms':>14} {'ratio':>6}"
    )
    for dtype in (torch.float32, torch.float64):
        torch.set_default_dtype(dtype)
        for dim, K in ((2, 1), (6, 1), (6, 5)):
            x = torch.randn(args.batch, dim)
            t_f, t_fh, t_tr = _time_evaluation(_dynamics(dim, K), x, args.repeats)
            name = str(dtype).removeprefix("torch.")
            print(
                f"{name:8} {dim:>2} {K:>2} {t_f:8.3f} {t_fh:9.3f} {t_fh / t_f:6.1f} "
                f"{t_tr:14.3f} {t_tr / t_f:6.1f}"
            )

    torch.set_default_dtype(torch.float32)
    print(
        f"\none dopri5 solve of {args.trajectories} trajectories, t in [0, 10], 50 outputs, "
        "rtol 1e-5, atol 1e-6, starts in [-5, 5]^d"
    )
    print(f"{'d':>2} {'K':>2} {'normalized V':>12} {'NFE':>6} {'seconds':>8}")
    for dim, K, normalize in ((2, 1, True), (6, 1, True), (6, 5, True), (6, 5, False)):
        dyn = _dynamics(dim, K)
        if K > 1:
            dyn.lyapunov.normalize = normalize
        model = StableNODE(dyn, rtol=1e-5, atol=1e-6)
        x0 = (2 * torch.rand(args.trajectories, dim) - 1) * 5
        t = torch.linspace(0, 10, 50)
        t0 = time.perf_counter()
        with torch.no_grad():
            model.integrate(x0, t)
        print(
            f"{dim:>2} {K:>2} {str(normalize):>12} {model.nfe:>6} {time.perf_counter() - t0:8.2f}"
        )


if __name__ == "__main__":
    main()
