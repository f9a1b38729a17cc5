"""Forward+backward cost of the TRPL projections beside a 256x256 MLP actor.

For each kind (kl, w2, frobenius) and covariance type (diag, full), at batch 256 and action
dims 6, 21, 38, 39, 100, times one forward+backward pass of the projection, and in the same
run one forward+backward pass of a 256x256 MLP actor at the same sizes, as the yardstick.
Medians of alternating repeats; eager, and with ``--compile`` also ``torch.compile``-d.

    python benchmarks/projection_speed.py --threads 2 --compile --out docs/projection_speed.md
"""

from __future__ import annotations

import argparse
import platform
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import emit_table, median_alternating  # noqa: E402

from torchrl_vlearn.modules import GaussianProjection  # noqa: E402


def make_inputs(batch: int, k: int, cov_type: str, device: str):
    g = torch.Generator().manual_seed(k)
    loc = torch.randn(batch, k, generator=g)
    old_loc = loc + 0.5 * torch.randn(batch, k, generator=g)
    std = torch.rand(batch, k, generator=g) + 0.5
    old_std = std * torch.exp(0.3 * torch.randn(batch, k, generator=g))
    if cov_type == "diag":
        scale, old_scale = std, old_std
    else:
        scale, old_scale = torch.diag_embed(std), torch.diag_embed(old_std)
    to = lambda t: t.to(device)  # noqa: E731
    return (
        to(loc).requires_grad_(),
        to(scale).requires_grad_(),
        to(old_loc),
        to(old_scale),
    )


def projection_step(kind, cov_type, batch, k, device, compiled):
    proj = GaussianProjection(kind, 0.05, 0.005, cov_type=cov_type).to(device)
    loc, scale, old_loc, old_scale = make_inputs(batch, k, cov_type, device)
    proj(loc, scale, old_loc, old_scale)  # value checks, once, eagerly
    forward = torch.compile(proj) if compiled else proj

    def step():
        new_loc, new_scale = forward(loc, scale, old_loc, old_scale)
        (new_loc.sum() + new_scale.sum()).backward()
        loc.grad = scale.grad = None

    return step


def actor_step(obs_dim, k, batch, device, compiled):
    net = torch.nn.Sequential(
        torch.nn.Linear(obs_dim, 256),
        torch.nn.ReLU(),
        torch.nn.Linear(256, 256),
        torch.nn.ReLU(),
        torch.nn.Linear(256, 2 * k),
    ).to(device)
    obs = torch.randn(batch, obs_dim, device=device)
    forward = torch.compile(net) if compiled else net

    def step():
        forward(obs).sum().backward()
        net.zero_grad(set_to_none=True)

    return step


def main():
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--dims", type=int, nargs="+", default=[6, 21, 38, 39, 100])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument(
        "--obs-dim", type=int, default=223, help="actor input size (DMC dog: 223)"
    )
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--calls", type=int, default=10)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "--compile", action="store_true", help="also time torch.compile"
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="write the markdown table here"
    )
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    modes = [False, True] if args.compile else [False]
    rows = []
    for k in args.dims:
        for compiled in modes:
            fns = {
                "actor": actor_step(args.obs_dim, k, args.batch, args.device, compiled)
            }
            for kind in ("kl", "w2", "frobenius"):
                for cov_type in ("diag", "full"):
                    fns[f"{kind}/{cov_type}"] = projection_step(
                        kind, cov_type, args.batch, k, args.device, compiled
                    )
            times = median_alternating(fns, repeats=args.repeats, calls=args.calls)
            row = {"k": k, "mode": "compiled" if compiled else "eager", **times}
            rows.append(row)
            print(
                " ".join(
                    (
                        f"{key}={value * 1e3:.3f}ms"
                        if isinstance(value, float)
                        else f"{key}={value}"
                    )
                    for key, value in row.items()
                ),
                flush=True,
            )
    names = [n for n in rows[0] if n not in ("k", "mode")]
    lines = [
        f"Forward+backward milliseconds per call (median of {args.repeats} alternating repeats of {args.calls} calls), "
        f"batch {args.batch}, device {args.device}, {torch.get_num_threads()} threads, torch {torch.__version__}, "
        f"{platform.processor() or platform.machine()}. In brackets: time relative to the actor.",
        "",
        "| action dim | mode | " + " | ".join(names) + " |",
        "|---|---|" + "---|" * len(names),
    ]
    for row in rows:
        cells = [f"{row['actor'] * 1e3:.2f}"] + [
            f"{row[n] * 1e3:.2f} ({row[n] / row['actor']:.3g}×)" for n in names[1:]
        ]
        lines.append(f"| {row['k']} | {row['mode']} | " + " | ".join(cells) + " |")
    emit_table(lines, args.out)


if __name__ == "__main__":
    main()
