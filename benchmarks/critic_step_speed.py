"""Time and FLOPs of a critic-only step (``optim.critic_updates > 1``), with and without
the online critics at s'.

A critic-only step needs the critics' loss alone: V(s) with gradient, the target critics at
s' and the projected policy for the importance weights. The online critics at s' feed only
the advantage, so ``VLearnLoss.critic_loss`` leaves them out when called alone. This script
builds the Vlearn recipe's agent and times the recipe's own critic-only step both ways, in
one process, alternating repeats, median:

- ``with online V(s')``: the loss is given every value ``value_predictions`` computes for
  the joint update (what the step computed before);
- ``critic values only``: ``critic_loss`` computes what it needs (the recipe's step);
- ``vmapped critics``: that step with ``VLearnLoss.stacked_ensemble`` off, the critics
  evaluated by ``torch.vmap`` over a functional call (the stacked ensemble's baseline).

At walker-walk sizes with preset=fast's network and at dog sizes with the paper's MLP::

    python benchmarks/critic_step_speed.py --threads 1
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from torchrl.data import Bounded

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
from _timing import emit_table, median_alternating  # noqa: E402
from update_speed import count_flops, make_batch  # noqa: E402

from recipes.common.loop import _make_critic_update  # noqa: E402
from recipes.vlearn.train import make_agent  # noqa: E402

# name -> (obs dim, action dim, recipe overrides)
CASES = {
    "walker-walk sizes, preset=fast": (24, 6, ["preset=fast"]),
    "dog sizes, preset=paper": (223, 38, ["preset=paper"]),
}


def critic_steps(obs_dim: int, act_dim: int, overrides: list[str], batch_size: int):
    """The recipe's critic-only step, and the same step given the joint update's values."""
    with initialize_config_dir(str(ROOT / "recipes/vlearn"), version_base="1.3"):
        cfg = compose("config", overrides=overrides)
    spec = Bounded(-torch.ones(act_dim), torch.ones(act_dim), shape=(act_dim,))
    torch.manual_seed(0)
    agent = make_agent(cfg, obs_dim, spec)
    loss = agent.loss_module
    torch.manual_seed(0)
    vmapped = make_agent(cfg, obs_dim, spec)
    vmapped.loss_module.stacked_ensemble = False

    def with_online_next(batch):
        with torch.no_grad():
            policy = loss.policy_params(batch)
        return loss.critic_loss(batch, policy, loss.value_predictions(batch))[0]

    batch = make_batch(obs_dim, act_dim, batch_size, agent.actor)
    steps = {
        "with online V(s')": dataclasses.replace(
            agent, critic_loss_fn=with_online_next
        ),
        "critic values only": agent,
        "vmapped critics": vmapped,
    }

    def timed(candidate):
        step = _make_critic_update(candidate, cfg.optim.max_grad_norm, None, False)
        return lambda: step(batch.clone())

    return {name: timed(candidate) for name, candidate in steps.items()}


def main():
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--calls", type=int, default=20)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)  # as the recipes do
    lines = [
        f"Critic-only step (median of {args.repeats} alternating repeats of {args.calls} "
        f"steps), batch {args.batch}, {torch.get_num_threads()} CPU threads, "
        f"torch {torch.__version__}.",
        "",
        "| case | with online V(s′): ms, GFLOP | critic values only: ms, GFLOP | time ratio | "
        "vmapped critics, values only: ms | stacked / vmapped |",
        "|---|---|---|---|---|---|",
    ]
    for case, (obs_dim, act_dim, overrides) in CASES.items():
        fns = critic_steps(obs_dim, act_dim, overrides, args.batch)
        times = median_alternating(fns, repeats=args.repeats, calls=args.calls)
        cells = [
            f"{times[name] * 1e3:.1f}, {count_flops(fns[name]) / 1e9:.3f}"
            for name in ("with online V(s')", "critic values only")
        ]
        old, new, vmap = (times[name] for name in fns)
        lines.append(
            f"| {case} | {cells[0]} | {cells[1]} | {new / old:.2f}× | "
            f"{vmap * 1e3:.1f} | {new / vmap:.2f}× |"
        )
        print(lines[-1], flush=True)
    emit_table(lines, args.out)


if __name__ == "__main__":
    main()
