"""How noisy are the actions a checkpoint's policy collects? Its entropy, in two measures.

Vlearn logs the entropy of its pre-squash Gaussian; TorchRL's SAC logs ``-log pi(a|s)`` of
actions drawn from its tanh-squashed policy, in the action box. This loads the last
checkpoint of a Vlearn or SAC run directory (``<run>/checkpoints/last.pt``), plays one
training-like episode with the stochastic policy on the run's own task, and reports both
over its states:

    python benchmarks/policy_entropy.py runs/<run> [--steps 300]

- ``gaussian``: the pre-squash Gaussian's differential entropy;
- ``squashed``: the mean of ``-log pi(a|s)`` over ``--samples`` actions per state, drawn
  from the policy's own (TanhNormal) distribution: SAC's ``train/entropy`` measure.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from recipes.common import make_environment  # noqa: E402
from recipes.common.trained import load_trained_run  # noqa: E402
from torchrl_vlearn.modules import gaussian_entropy  # noqa: E402


def policy_entropy(
    run_dir: Path, *, steps: int = 300, samples: int = 256, seed: int = 0
) -> dict[str, float]:
    """Mean pre-squash and squashed entropy over ``steps`` states of one stochastic play
    of ``run_dir``'s last checkpoint, and the std's min / median / max over states and
    dimensions."""
    run = load_trained_run(run_dir)
    cfg, actor, norm = run.cfg, run.agent.actor, run.obs_norm
    torch.manual_seed(seed)
    env = make_environment(cfg.env)
    env.set_seed(seed)

    gaussian, squashed, stds = [], [], []
    td = env.reset()
    with torch.no_grad():
        for _ in range(steps):
            inputs = td.select("observation").clone()
            if norm is not None:
                inputs["observation"] = norm(inputs["observation"])
            dist = actor.get_dist(inputs)
            gaussian.append(gaussian_entropy(inputs["scale"]))
            actions = dist.sample((samples,))
            squashed.append(-dist.log_prob(actions).mean())
            stds.append(inputs["scale"])
            td["action"] = actions[0]
            td = env.step(td)["next"]
            if td["done"].any():
                td = env.reset()
    env.close()
    std = torch.stack(stds)
    return {
        "task": cfg.env.name,
        "gaussian": torch.stack(gaussian).mean().item(),
        "squashed": torch.stack(squashed).mean().item(),
        "std_min": std.min().item(),
        "std_median": std.median().item(),
        "std_max": std.max().item(),
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--steps", type=int, default=300, help="policy steps played")
    parser.add_argument("--samples", type=int, default=256, help="actions per state")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    out = policy_entropy(
        args.run_dir, steps=args.steps, samples=args.samples, seed=args.seed
    )
    print(f"{args.run_dir}: {out['task']}, {args.steps} states")
    print(f"  pre-squash Gaussian entropy: {out['gaussian']:.1f} nats")
    print(f"  squashed entropy (-log pi):  {out['squashed']:.1f} nats")
    print(
        f"  std per dimension: min {out['std_min']:.3f}, median "
        f"{out['std_median']:.3f}, max {out['std_max']:.3f}"
    )


if __name__ == "__main__":
    main()
