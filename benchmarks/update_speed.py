"""Updates per second of a full update step: VLearnLoss against TorchRL's SACLoss.

One update = loss forward, backward, optimizer step(s) and target update, on a random replay
batch already in memory. In one process and one run, alternating repeats, median:

- ``vlearn``: VLearnLoss, twin V, KL projection (diag), TanhNormal actor; eager;
- ``vlearn-vmap``: the same with ``stacked_ensemble=False``: the critics evaluated by
  ``torch.vmap`` over a functional call, as TorchRL's losses do (the lever's baseline);
- ``vlearn-compiled``: the same update step under ``torch.compile`` (with ``--compile``);
- ``sac``: TorchRL's ``SACLoss``, twin Q, TanhNormal actor, auto-alpha, set up as TorchRL's SAC
  recipe does (separate actor / critic / alpha Adam optimizers, ``SoftUpdate``); eager.

All with 256x256 MLPs and batch 256, at DMC-dog sizes (obs 223, act 38) and cheetah sizes
(obs 17, act 6). Also reports the compute bound: the update's FLOPs (counted by
``torch.utils.flop_counter``) over the machine's measured matmul throughput at these shapes,
and the share of the VLearn update spent in the KL projection.

    python benchmarks/update_speed.py --threads 2 --compile --out docs/update_speed.md
"""

from __future__ import annotations

import argparse
import platform
import sys
from pathlib import Path

import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import flop_registry
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import emit_table, median_alternating, time_call  # noqa: E402

from torchrl_vlearn.modules import GaussianProjection, TRPLProjection  # noqa: E402
from torchrl_vlearn.objectives import VLearnLoss  # noqa: E402

SIZES = {"dog": (223, 38), "cheetah": (17, 6)}
HIDDEN = (256, 256)


def make_actor(obs_dim: int, act_dim: int) -> ProbabilisticActor:
    net = torch.nn.Sequential(
        MLP(
            in_features=obs_dim,
            out_features=2 * act_dim,
            num_cells=HIDDEN,
            activation_class=torch.nn.ReLU,
        ),
        NormalParamExtractor(scale_mapping="biased_softplus_1.0"),
    )
    return ProbabilisticActor(
        TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": -torch.ones(act_dim), "high": torch.ones(act_dim)},
        return_log_prob=True,
    )


def make_batch(obs_dim: int, act_dim: int, batch: int, actor) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    td = TensorDict(
        observation=torch.randn(batch, obs_dim, generator=g), batch_size=[batch]
    )
    with torch.no_grad():
        td = actor(td)
    td["next"] = TensorDict(
        observation=torch.randn(batch, obs_dim, generator=g),
        reward=torch.randn(batch, 1, generator=g),
        done=torch.zeros(batch, 1, dtype=torch.bool),
        terminated=torch.zeros(batch, 1, dtype=torch.bool),
        batch_size=[batch],
    )
    return td.exclude("loc", "scale")


def vlearn_update(obs_dim, act_dim, batch, compiled, stacked_ensemble=True):
    torch.manual_seed(0)
    actor = make_actor(obs_dim, act_dim)
    critic = ValueOperator(
        MLP(
            in_features=obs_dim,
            out_features=1,
            num_cells=HIDDEN,
            activation_class=torch.nn.ReLU,
        ),
        in_keys=["observation"],
    )
    loss = VLearnLoss(
        actor,
        critic,
        projection=TRPLProjection("kl", 0.05, 0.005),
        check_inputs=False,
        stacked_ensemble=stacked_ensemble,
    )
    loss.make_value_estimator(gamma=0.99)
    # fused Adam: one kernel per parameter group (on CPU 4x faster than foreach here).
    critic_opt = torch.optim.Adam(
        loss.value_network_params.values(True, True), lr=3e-4, fused=True
    )
    actor_opt = torch.optim.Adam(
        loss.actor_network_params.values(True, True), lr=3e-4, fused=True
    )
    updater = SoftUpdate(loss, tau=5e-3)
    data = make_batch(obs_dim, act_dim, batch, actor)
    critic_params = list(loss.value_network_params.values(True, True))
    actor_params = list(loss.actor_network_params.values(True, True))

    def step():
        out = loss(data)
        (out["loss_critic"] + out["loss_actor"] + out["loss_trust_region"]).backward()
        torch.nn.utils.clip_grad_norm_(critic_params, 40.0, foreach=True)
        torch.nn.utils.clip_grad_norm_(actor_params, 40.0, foreach=True)
        critic_opt.step()
        actor_opt.step()
        critic_opt.zero_grad(set_to_none=True)
        actor_opt.zero_grad(set_to_none=True)
        updater.step()
        return out

    return torch.compile(step) if compiled else step


def sac_update(obs_dim, act_dim, batch, fused=False):
    torch.manual_seed(0)
    actor = make_actor(obs_dim, act_dim)
    qvalue = ValueOperator(
        MLP(
            in_features=obs_dim + act_dim,
            out_features=1,
            num_cells=HIDDEN,
            activation_class=torch.nn.ReLU,
        ),
        in_keys=["action", "observation"],
    )
    loss = SACLoss(
        actor,
        qvalue,
        num_qvalue_nets=2,
        loss_function="l2",
        delay_actor=False,
        delay_qvalue=True,
        alpha_init=1.0,
        target_entropy=-float(act_dim),
    )
    loss.make_value_estimator(gamma=0.99)
    # TorchRL's recipe uses the default Adam; ``fused`` is our lever, given to SAC too.
    opt = {"fused": True} if fused else {}
    actor_opt = torch.optim.Adam(
        list(loss.actor_network_params.flatten_keys().values()), lr=3e-4, **opt
    )
    critic_opt = torch.optim.Adam(
        list(loss.qvalue_network_params.flatten_keys().values()), lr=3e-4, **opt
    )
    alpha_opt = torch.optim.Adam([loss.log_alpha], lr=3e-4, **opt)
    updater = SoftUpdate(loss, eps=0.995)
    data = make_batch(obs_dim, act_dim, batch, actor)

    def step():
        out = loss(data)
        (out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]).backward()
        for opt in (actor_opt, critic_opt, alpha_opt):
            opt.step()
            opt.zero_grad(set_to_none=True)
        updater.step()
        return out

    return step


def kl_projection_step(act_dim, batch):
    """Forward+backward of the KL projection alone, at the shapes of the update."""
    proj = GaussianProjection("kl", 0.05, 0.005)
    g = torch.Generator().manual_seed(1)
    loc = torch.randn(batch, act_dim, generator=g, requires_grad=True)
    scale = (torch.rand(batch, act_dim, generator=g) + 0.5).requires_grad_()
    old_loc, old_scale = loc.detach() + 0.1, scale.detach() * 1.2

    def step():
        a, b = proj(loc, scale, old_loc, old_scale)
        (a.sum() + b.sum()).backward()

    return step


class _FlopCounter(TorchDispatchMode):
    """Sums torch's registered FLOP formulas (matmuls, convolutions) over every op run.

    ``FlopCounterMode`` itself cannot be used here: its module tracker hashes modules, and
    the loss's ``TensorDictParams`` refuse ``bool()``.
    """

    total = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        formula = flop_registry.get(func._overloadpacket)
        if formula is not None:
            self.total += formula(*args, **kwargs, out_val=out)
        return out


def count_flops(step) -> int:
    step()  # lazy initialisation outside the count
    with _FlopCounter() as counter:
        step()
    return counter.total


def matmul_throughput(obs_dim: int, batch: int) -> float:
    """FLOP/s of the update's dominant matmul shapes (batch x 256 x 256, batch x obs x 256)."""
    a, w1 = torch.randn(batch, 256), torch.randn(256, 256)
    b, w2 = torch.randn(batch, obs_dim), torch.randn(obs_dim, 256)
    flops = 2 * batch * 256 * 256 + 2 * batch * obs_dim * 256
    seconds = time_call(lambda: (a @ w1, b @ w2), calls=200, burn_in=20)
    return flops / seconds


def main():
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--sizes", nargs="+", default=list(SIZES), choices=list(SIZES))
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--calls", type=int, default=20)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--compile", action="store_true")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    lines = [
        f"Updates per second (median of {args.repeats} alternating repeats of {args.calls} updates), "
        f"batch {args.batch}, 256x256 MLPs, {torch.get_num_threads()} CPU threads, torch {torch.__version__}, "
        f"{platform.processor() or platform.machine()}.",
        "",
        "| size (obs, act) | SACLoss eager | SACLoss eager, fused Adam | VLearn eager, vmapped "
        "critics | ratio | VLearn eager | ratio | VLearn compiled | ratio | KL projection share | "
        "SAC GFLOP/update | VLearn GFLOP/update | VLearn compute bound (upd/s) | "
        "VLearn efficiency |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for size in args.sizes:
        obs_dim, act_dim = SIZES[size]
        fns = {
            "sac": sac_update(obs_dim, act_dim, args.batch),
            "sac-fused-adam": sac_update(obs_dim, act_dim, args.batch, fused=True),
            "vlearn-vmap": vlearn_update(obs_dim, act_dim, args.batch, False, False),
            "vlearn": vlearn_update(obs_dim, act_dim, args.batch, False),
        }
        if args.compile:
            fns["vlearn-compiled"] = vlearn_update(obs_dim, act_dim, args.batch, True)
        fns["kl-projection"] = kl_projection_step(act_dim, args.batch)
        times = median_alternating(fns, repeats=args.repeats, calls=args.calls)
        flops = count_flops(vlearn_update(obs_dim, act_dim, args.batch, False))
        sac_flops = count_flops(sac_update(obs_dim, act_dim, args.batch))
        bound = matmul_throughput(obs_dim, args.batch) / flops
        ups = {name: 1.0 / t for name, t in times.items()}
        compiled = (
            f"{ups['vlearn-compiled']:.1f} | {ups['vlearn-compiled'] / ups['sac']:.2f}×"
            if args.compile
            else "— | —"
        )
        lines.append(
            f"| {size} ({obs_dim}, {act_dim}) | {ups['sac']:.1f} | {ups['sac-fused-adam']:.1f} | "
            f"{ups['vlearn-vmap']:.1f} | {ups['vlearn-vmap'] / ups['sac']:.2f}× | "
            f"{ups['vlearn']:.1f} | {ups['vlearn'] / ups['sac']:.2f}× | {compiled} | "
            f"{times['kl-projection'] / times['vlearn']:.0%} | {sac_flops / 1e9:.3f} | "
            f"{flops / 1e9:.3f} | {bound:.0f} | "
            f"{ups['vlearn'] / bound:.0%} |"
        )
        print(lines[-1], flush=True)
    emit_table(lines, args.out)


if __name__ == "__main__":
    main()
