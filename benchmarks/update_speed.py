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

On a GPU (``--device cuda``) two more candidates, with ``--cudagraphs``: each compiled update
step recorded as a CUDA graph by tensordict's ``CudaGraphModule`` and replayed, as TorchRL's
SAC recipe does with ``compile.cudagraphs``,

- ``vlearn-cudagraph``: the VLearn step, compiled and graphed;
- ``sac-cudagraph``: TorchRL's SAC step, the same, so that the GPU ratio compares like with
  like (SAC's eager step on a GPU is launch-bound, and graphs remove exactly that);

    python benchmarks/update_speed.py --device cuda --compile --cudagraphs --out update_speed_gpu.md

The batch is passed to every step as its argument, as a training loop passes each sample (a
graph replay copies it into the graph's input buffers first, and that copy is timed).
"""

from __future__ import annotations

import argparse
import functools
import platform
import sys
from pathlib import Path

import torch
from tensordict import TensorDict
from tensordict.nn import CudaGraphModule, NormalParamExtractor, TensorDictModule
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
GRAPH_WARMUP = 5  # calls before a CUDA graph records (as TorchRL's SAC recipe); compile in them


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
    """A replay batch on the actor's device, the same numbers on every device."""
    device = next(actor.parameters()).device
    g = torch.Generator().manual_seed(0)
    td = TensorDict(
        observation=torch.randn(batch, obs_dim, generator=g), batch_size=[batch]
    )
    td["next"] = TensorDict(
        observation=torch.randn(batch, obs_dim, generator=g),
        reward=torch.randn(batch, 1, generator=g),
        done=torch.zeros(batch, 1, dtype=torch.bool),
        terminated=torch.zeros(batch, 1, dtype=torch.bool),
        batch_size=[batch],
    )
    td = td.to(device)
    with torch.no_grad():
        td = actor(td)
    return td.exclude("loc", "scale")


def adam(params, *, fused: bool, capturable: bool) -> torch.optim.Adam:
    """Adam as the candidates use it: ``capturable`` keeps its step count on the GPU, which
    a CUDA graph needs (TorchRL's SAC recipe sets it with ``compile.cudagraphs``)."""
    options = {"fused": True} if fused else {}
    if capturable:
        options["capturable"] = True
    return torch.optim.Adam(list(params), lr=3e-4, **options)


def as_candidate(step, data: TensorDict, mode: str):
    """``step(data)`` as a call without arguments: eager, compiled, or compiled and
    replayed as a CUDA graph (``CudaGraphModule``: inputs copied into the graph's buffers,
    the whole step one launch)."""
    if mode != "eager":
        step = torch.compile(step)
    if mode == "cudagraph":
        step = CudaGraphModule(step, in_keys=[], out_keys=[], warmup=GRAPH_WARMUP)
    return functools.partial(step, data)


def vlearn_update(
    obs_dim, act_dim, batch, mode="eager", stacked_ensemble=True, device="cpu"
):
    torch.manual_seed(0)
    with torch.device(device):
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
    capturable = mode == "cudagraph"
    critic_params = list(loss.value_network_params.values(True, True))
    actor_params = list(loss.actor_network_params.values(True, True))
    critic_opt = adam(critic_params, fused=True, capturable=capturable)
    actor_opt = adam(actor_params, fused=True, capturable=capturable)
    updater = SoftUpdate(loss, tau=5e-3)

    def step(data):
        out = loss(data)
        (out["loss_critic"] + out["loss_actor"] + out["loss_trust_region"]).backward()
        torch.nn.utils.clip_grad_norm_(critic_params, 40.0, foreach=True)
        torch.nn.utils.clip_grad_norm_(actor_params, 40.0, foreach=True)
        critic_opt.step()
        actor_opt.step()
        critic_opt.zero_grad(set_to_none=True)
        actor_opt.zero_grad(set_to_none=True)
        updater.step()
        return out.detach()

    return as_candidate(step, make_batch(obs_dim, act_dim, batch, actor), mode)


def sac_update(obs_dim, act_dim, batch, fused=False, mode="eager", device="cpu"):
    torch.manual_seed(0)
    with torch.device(device):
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
    capturable = mode == "cudagraph"
    optimizers = [
        adam(params, fused=fused, capturable=capturable)
        for params in (
            loss.actor_network_params.flatten_keys().values(),
            loss.qvalue_network_params.flatten_keys().values(),
            [loss.log_alpha],
        )
    ]
    updater = SoftUpdate(loss, eps=0.995)

    def step(data):
        out = loss(data)
        (out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]).backward()
        for opt in optimizers:
            opt.step()
            opt.zero_grad(set_to_none=True)
        updater.step()
        return out.detach()

    return as_candidate(step, make_batch(obs_dim, act_dim, batch, actor), mode)


def kl_projection_step(act_dim, batch, device="cpu"):
    """Forward+backward of the KL projection alone, at the shapes of the update."""
    proj = GaussianProjection("kl", 0.05, 0.005)
    g = torch.Generator().manual_seed(1)
    loc = torch.randn(batch, act_dim, generator=g).to(device).requires_grad_()
    scale = (torch.rand(batch, act_dim, generator=g) + 0.5).to(device).requires_grad_()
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


def matmul_throughput(obs_dim: int, batch: int, device: str, synchronize) -> float:
    """FLOP/s of the update's dominant matmul shapes (batch x 256 x 256, batch x obs x 256)."""
    with torch.device(device):
        a, w1 = torch.randn(batch, 256), torch.randn(256, 256)
        b, w2 = torch.randn(batch, obs_dim), torch.randn(obs_dim, 256)
    flops = 2 * batch * 256 * 256 + 2 * batch * obs_dim * 256
    seconds = time_call(
        lambda: (a @ w1, b @ w2), calls=200, burn_in=20, synchronize=synchronize
    )
    return flops / seconds


def machine(device: str) -> str:
    if device.startswith("cuda"):
        return f"{torch.cuda.get_device_name(device)} (GPU)"
    cpu = platform.processor() or platform.machine()
    return f"{torch.get_num_threads()} CPU threads, {cpu}"


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--sizes", nargs="+", default=list(SIZES), choices=list(SIZES))
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--calls", type=int, default=20)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--device", default="cpu", help="cpu (default) or cuda[:N]")
    parser.add_argument("--compile", action="store_true")
    parser.add_argument(
        "--cudagraphs",
        action="store_true",
        help="also the compiled VLearn and SAC steps replayed as CUDA graphs (GPU only)",
    )
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    cuda = args.device.startswith("cuda")
    if cuda and not torch.cuda.is_available():
        parser.error(
            f"--device {args.device}: torch.cuda.is_available() is False here "
            f"(torch {torch.__version__}); run on a GPU machine or leave --device out."
        )
    if args.cudagraphs and not cuda:
        parser.error(
            "--cudagraphs records CUDA graphs and needs --device cuda; on a CPU leave it "
            "out (--compile alone measures the compiled step)."
        )
    return args


def main():
    args = parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = args.device
    sync = torch.cuda.synchronize if device.startswith("cuda") else None
    lines = [
        f"Updates per second (median of {args.repeats} alternating repeats of {args.calls} "
        f"updates), batch {args.batch}, 256x256 MLPs, {machine(device)}, "
        f"torch {torch.__version__}.",
        "",
    ]
    for size in args.sizes:
        obs_dim, act_dim = SIZES[size]
        shape = (obs_dim, act_dim, args.batch)
        fns = {
            "sac": sac_update(*shape, device=device),
            "sac-fused-adam": sac_update(*shape, fused=True, device=device),
            "vlearn-vmap": vlearn_update(*shape, stacked_ensemble=False, device=device),
            "vlearn": vlearn_update(*shape, device=device),
        }
        if args.compile:
            fns["vlearn-compiled"] = vlearn_update(*shape, "compiled", device=device)
        if args.cudagraphs:
            fns["vlearn-cudagraph"] = vlearn_update(*shape, "cudagraph", device=device)
            fns["sac-cudagraph"] = sac_update(*shape, mode="cudagraph", device=device)
        fns["kl-projection"] = kl_projection_step(act_dim, args.batch, device)
        times = median_alternating(
            fns,
            repeats=args.repeats,
            calls=args.calls,
            burn_in=GRAPH_WARMUP + 3,  # past a graph's recording, for every candidate
            synchronize=sync,
        )
        flops = count_flops(vlearn_update(*shape, device=device))
        sac_flops = count_flops(sac_update(*shape, device=device))
        bound = matmul_throughput(obs_dim, args.batch, device, sync) / flops
        ups = {name: 1.0 / t for name, t in times.items()}
        columns = {
            "size (obs, act)": f"{size} ({obs_dim}, {act_dim})",
            "SACLoss eager": f"{ups['sac']:.1f}",
            "SACLoss eager, fused Adam": f"{ups['sac-fused-adam']:.1f}",
        }
        for name, title in [
            ("vlearn-vmap", "VLearn eager, vmapped critics"),
            ("vlearn", "VLearn eager"),
            ("vlearn-compiled", "VLearn compiled"),
            ("vlearn-cudagraph", "VLearn compiled + CUDA graph"),
        ]:
            if name in ups:
                columns[title] = f"{ups[name]:.1f}"
                columns[f"{title} / SAC eager"] = f"{ups[name] / ups['sac']:.2f}×"
        if args.cudagraphs:
            columns["SACLoss compiled + CUDA graph"] = f"{ups['sac-cudagraph']:.1f}"
            columns["VLearn graph / SAC graph"] = (
                f"{ups['vlearn-cudagraph'] / ups['sac-cudagraph']:.2f}×"
            )
        columns |= {
            "KL projection share": f"{times['kl-projection'] / times['vlearn']:.0%}",
            "SAC GFLOP/update": f"{sac_flops / 1e9:.3f}",
            "VLearn GFLOP/update": f"{flops / 1e9:.3f}",
            "VLearn compute bound (upd/s)": f"{bound:.0f}",
            "VLearn efficiency": f"{ups['vlearn'] / bound:.0%}",
        }
        if len(lines) == 2:
            lines += [
                "| " + " | ".join(columns) + " |",
                "|" + "---|" * len(columns),
            ]
        lines.append("| " + " | ".join(columns.values()) + " |")
        print(lines[-1], flush=True)
    emit_table(lines, args.out)


if __name__ == "__main__":
    main()
