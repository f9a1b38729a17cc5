"""Gradient noise scale of a trained run's actor and critic, read from its checkpoint.

The gradient of a batch of B transitions, g_B, estimates the replay buffer's full gradient G
with covariance Σ/B (Σ: the covariance of one transition's gradient), so

    E|g_B|² = |G|² + tr(Σ) / B.

The *simple noise scale* B_noise = tr(Σ) / |G|² (McCandlish et al. 2018, "An Empirical Model
of Large-Batch Training") is the batch size at which the batch gradient's noise is as large
as its signal. Far above the training batch, each step's direction is mostly noise and a
larger batch gives a better step; far below, a larger batch buys little. Both terms are
estimated without bias from the mean squared norms of K independent small and K big
batches (as in that paper's appendix A), with a bootstrap over the batches for the interval.
The cosine between the gradients of two independent training-size batches is reported
as well, as a direct reading of the same thing (≈ 1 / (1 + B_noise / B) when B_noise is
large). The same numbers in Adam's coordinates (each gradient scaled by the checkpoint's
1 / (√v̂ + ε), the step Adam would take) read the noise where the optimiser steps.

It runs on the Vlearn and SAC recipes' checkpoints alike (the gradient of each optimiser
group's own loss terms, as the recipe's update computes them), so their actors'
gradients can be compared at equal frames on the same task::

    python benchmarks/gradient_noise.py results/learning/vlearn-fast_walker-walk_s0 \\
        results/learning/sac-fastnet_walker-walk_s0 --out docs/figures/gradient_noise.md

It needs runs saved with ``checkpoint.replay_buffer=true`` (``benchmarks/learning.py``
saves them so). Read-only: the checkpoint is not changed.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from recipes.common import normalize_transitions  # noqa: E402
from recipes.common.trained import load_trained_run  # noqa: E402


def batch_gradients(agent, replay_buffer, obs_norm, batch_size: int, count: int):
    """``count`` gradients, each of an independent batch: {group name: [count, n]}."""
    # SAC's temperature is one scalar: no noise scale to read there
    grads = {group.name: [] for group in agent.groups if group.name != "alpha"}
    for _ in range(count):
        # uniform with replacement over the whole buffer, as its sampler draws
        rows = torch.randint(len(replay_buffer), (batch_size,))
        batch = replay_buffer.storage[rows]
        if obs_norm is not None:
            batch = normalize_transitions(batch, obs_norm)
        out = agent.loss_module(batch)
        for group in agent.groups:
            if group.name not in grads:
                continue
            terms = sum(out[k] for k in group.loss_keys)
            parts = torch.autograd.grad(
                terms, group.params, retain_graph=True, allow_unused=True
            )
            grads[group.name].append(
                torch.cat(
                    [
                        (torch.zeros_like(p) if g is None else g).reshape(-1)
                        for p, g in zip(group.params, parts)
                    ]
                ).double()
            )
    return {name: torch.stack(g) for name, g in grads.items()}


def noise_scale(small_sq: np.ndarray, big_sq: np.ndarray, b_small: int, b_big: int):
    """B_noise = tr(Σ) / |G|² from the squared norms of small and big batch gradients."""
    s, b = small_sq.mean(), big_sq.mean()
    signal = (b_big * b - b_small * s) / (b_big - b_small)  # |G|²
    trace = (s - b) / (1 / b_small - 1 / b_big)  # tr(Σ)
    if signal <= 0:  # the big batches' norms fall as 1/B: noise all the way down
        return np.inf
    return max(trace, 0.0) / signal  # no fall at all: no measurable noise


def adam_preconditioner(group) -> torch.Tensor:
    """1 / (√v̂ + ε) of the group's Adam state, flattened as its gradients are: the
    per-coordinate scale Adam's step applies, so that the noise is also read in the
    coordinates the optimiser steps in."""
    optimizer = group.optimizer
    (param_group,) = optimizer.param_groups
    _, beta2 = param_group["betas"]
    scales = []
    for p in group.params:
        state = optimizer.state.get(p)
        if not state:  # never stepped: Adam's first step is the sign of the gradient
            raise ValueError(
                f"the {group.name} optimiser has no Adam state: expected a checkpoint "
                "written after at least one update."
            )
        v_hat = state["exp_avg_sq"] / (1 - beta2 ** float(state["step"]))
        scales.append((1 / (v_hat.sqrt() + param_group["eps"])).reshape(-1))
    return torch.cat(scales).double()


def _statistics(small: torch.Tensor, big: torch.Tensor, b_small, b_big, rng) -> dict:
    """Noise scale with its bootstrap interval, and the two-batch cosine."""
    count = len(small)
    small_sq = (small**2).sum(-1).numpy()
    big_sq = (big**2).sum(-1).numpy()
    boot = [
        noise_scale(
            rng.choice(small_sq, count), rng.choice(big_sq, count), b_small, b_big
        )
        for _ in range(2000)
    ]
    # order statistics, not interpolation: a resample may have no signal (∞)
    low, high = np.percentile(boot, [2.5, 97.5], method="nearest")
    pairs = small.reshape(count // 2, 2, -1)
    cosine = torch.nn.functional.cosine_similarity(pairs[:, 0], pairs[:, 1], dim=-1)
    return {
        "cosine": float(cosine.mean()),
        "cosine_se": float(cosine.std() / np.sqrt(len(cosine))),
        "noise_scale": float(noise_scale(small_sq, big_sq, b_small, b_big)),
        "low": float(low),
        "high": float(high),
    }


def measure(
    run_dir: Path, b_small: int, b_big: int, count: int, seed: int
) -> list[dict]:
    run = load_trained_run(run_dir, replay_buffer=True)
    cfg, agent, frames = run.cfg, run.agent, run.frames
    torch.manual_seed(seed)
    small = batch_gradients(agent, run.replay_buffer, run.obs_norm, b_small, count)
    big = batch_gradients(agent, run.replay_buffer, run.obs_norm, b_big, count)
    rng = np.random.default_rng(seed)
    rows = []
    for group in agent.groups:
        if group.name not in small:
            continue
        scale = adam_preconditioner(group)
        raw = _statistics(small[group.name], big[group.name], b_small, b_big, rng)
        adam = _statistics(
            small[group.name] * scale, big[group.name] * scale, b_small, b_big, rng
        )
        rows.append(
            {
                "run": run_dir.name,
                "algorithm": cfg.algorithm,
                "frames": frames,
                "group": group.name,
                "batch": cfg.optim.batch_size,
                **raw,
                **{f"adam_{k}": v for k, v in adam.items()},
            }
        )
    return rows


def _fmt(x: float) -> str:
    return "∞" if not np.isfinite(x) else f"{x:,.0f}"


def table(rows: list[dict], command: str, small: int) -> str:
    lines = [
        f"Made by `{command}`.",
        "",
        f"| run | frames | gradient of | cosine of two batches of {small} (± s.e.) "
        "| noise scale B_noise [95% CI] | B_noise / training batch "
        "| B_noise in Adam's coordinates [95% CI] |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['run']} | {r['frames']} | {r['group']} | {r['cosine']:.3f} ± "
            f"{r['cosine_se']:.3f} | {_fmt(r['noise_scale'])} [{_fmt(r['low'])}, "
            f"{_fmt(r['high'])}] | {r['noise_scale'] / r['batch']:.1f} | "
            f"{_fmt(r['adam_noise_scale'])} [{_fmt(r['adam_low'])}, "
            f"{_fmt(r['adam_high'])}] |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> str:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("runs", nargs="+", type=Path, help="run directories")
    parser.add_argument("--small", type=int, default=256, help="small batch size")
    parser.add_argument("--big", type=int, default=4096, help="big batch size")
    parser.add_argument(
        "--count", type=int, default=32, help="batches of each size (even)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, help="markdown table to write")
    args = parser.parse_args(argv)
    if args.count < 4 or args.count % 2:
        parser.error(f"--count={args.count}: expected an even number >= 4")
    if not 0 < args.small < args.big:
        parser.error(f"--small={args.small} --big={args.big}: expected 0 < small < big")
    torch.set_num_threads(args.threads)
    rows = []
    for run in args.runs:
        rows += measure(run, args.small, args.big, args.count, args.seed)
    command = "python benchmarks/gradient_noise.py " + " ".join(argv or sys.argv[1:])
    text = table(rows, command, args.small)
    print(text)
    if args.out:
        args.out.write_text(text)
    return text


if __name__ == "__main__":
    main()
