"""On a GPU: the loss and the projection give the CPU's numbers, launch no host sync, and an
update replayed as a CUDA graph is the eager update.

Skipped where CUDA is missing (CI has none); ``benchmarks/gpu_check.sh`` runs them on a GPU
machine. STYLE asks the projection and the loss to be free of host syncs so that they compile
and record as graphs: on the CPU in eager mode the KL solve reads one host value a call to
stop early (free there), on a GPU it must not.
"""

from __future__ import annotations

import pytest
import torch
from conftest import make_actor, make_batch, make_critic
from tensordict.nn import CudaGraphModule
from torchrl.objectives import SoftUpdate

from torchrl_vlearn.modules import GaussianProjection, TRPLProjection
from torchrl_vlearn.objectives import VLearnLoss

pytestmark = pytest.mark.skipif(
    not torch.cuda.is_available(), reason="needs a CUDA device"
)


def make_loss(kind: str = "kl") -> VLearnLoss:
    torch.manual_seed(0)
    loss = VLearnLoss(
        make_actor("normal"),
        make_critic(),
        projection=TRPLProjection(kind, 0.05, 0.005),
        check_inputs=False,  # its finiteness check reads a host value by design
    )
    loss.make_value_estimator(gamma=0.99)
    return loss


def float64_batch(seed: int = 0):
    batch = make_batch(make_actor("normal"), seed=seed)
    return batch.apply(lambda x: x.double() if x.is_floating_point() else x)


def loss_and_grads(loss: VLearnLoss, batch) -> tuple[torch.Tensor, list[torch.Tensor]]:
    out = loss(batch)
    total = out["loss_critic"] + out["loss_actor"] + out["loss_trust_region"]
    params = [p for p in loss.parameters() if p.requires_grad]
    grads = torch.autograd.grad(total, params, allow_unused=True)
    return total.detach().cpu(), [
        torch.zeros_like(p).cpu() if g is None else g.cpu()
        for p, g in zip(params, grads)
    ]


@pytest.mark.parametrize("kind", ["kl", "w2", "frobenius"])
def test_vlearn_loss_on_cuda_matches_cpu_in_float64(kind):
    cpu = make_loss(kind).double()
    gpu = make_loss(kind).double().to("cuda")  # same seed: the same parameters
    batch = float64_batch()
    loss_cpu, grads_cpu = loss_and_grads(cpu, batch)
    loss_gpu, grads_gpu = loss_and_grads(gpu, batch.to("cuda"))
    torch.testing.assert_close(loss_gpu, loss_cpu, rtol=1e-9, atol=1e-12)
    for g_gpu, g_cpu in zip(grads_gpu, grads_cpu):
        torch.testing.assert_close(g_gpu, g_cpu, rtol=1e-8, atol=1e-11)


def test_kl_projection_on_cuda_matches_cpu_in_float64():
    g = torch.Generator().manual_seed(3)
    loc = torch.randn(256, 38, generator=g, dtype=torch.float64)
    scale = torch.rand(256, 38, generator=g, dtype=torch.float64) + 0.2
    old_loc = loc + 0.3 * torch.randn(256, 38, generator=g, dtype=torch.float64)
    old_scale = scale * torch.exp(0.3 * torch.randn(256, 38, generator=g).double())
    projection = GaussianProjection("kl", 0.05, 0.005)
    results = []
    for device in ("cpu", "cuda"):
        inputs = [t.to(device).requires_grad_() for t in (loc, scale)]
        proj_loc, proj_scale = projection(*inputs, old_loc.to(device), old_scale.to(device))
        (proj_loc.sin().sum() + proj_scale.log().sum()).backward()
        results.append([t.detach().cpu() for t in (proj_loc, proj_scale)])
        results[-1] += [t.grad.cpu() for t in inputs]
    for on_gpu, on_cpu in zip(*results[::-1]):
        torch.testing.assert_close(on_gpu, on_cpu, rtol=1e-9, atol=1e-11)


def test_vlearn_loss_forward_backward_on_cuda_never_syncs_with_host():
    loss = make_loss().to("cuda")
    batch = make_batch(make_actor("normal")).to("cuda")
    loss(batch)  # first call: lazy initialisation may read host values
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        out = loss(batch)
        (out["loss_critic"] + out["loss_actor"] + out["loss_trust_region"]).backward()
    finally:
        torch.cuda.set_sync_debug_mode("default")


def test_update_replayed_as_cuda_graph_equals_eager_updates():
    def make_update(loss):
        optimizer = torch.optim.Adam(loss.parameters(), lr=1e-3, capturable=True)
        updater = SoftUpdate(loss, tau=0.05)

        def update(batch):
            optimizer.zero_grad()
            out = loss(batch)
            (out["loss_critic"] + out["loss_actor"] + out["loss_trust_region"]).backward()
            optimizer.step()
            updater.step()
            return out.detach()

        return update

    eager_loss = make_loss().to("cuda")
    graph_loss = make_loss().to("cuda")  # same seed: the same parameters
    eager = make_update(eager_loss)
    graphed = CudaGraphModule(make_update(graph_loss), in_keys=[], out_keys=[], warmup=2)
    for i in range(6):  # two warm-up calls, the recording, three replays
        batch = make_batch(make_actor("normal"), seed=i).to("cuda")
        eager_out = eager(batch.clone())
        graph_out = graphed(batch.clone())
        torch.testing.assert_close(
            graph_out["loss_critic"], eager_out["loss_critic"], rtol=1e-4, atol=1e-6
        )
    for (name, p_graph), p_eager in zip(
        graph_loss.named_parameters(), eager_loss.parameters()
    ):
        torch.testing.assert_close(p_graph, p_eager, rtol=1e-4, atol=1e-6, msg=name)
