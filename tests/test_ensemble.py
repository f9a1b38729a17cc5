"""Tests of :func:`torchrl_vlearn.modules.stacked_forward`: an ensemble evaluated by
batched matmuls must give each member's own output and the same gradients as
``torch.vmap`` over a functional call, which is what TorchRL's losses use."""

from __future__ import annotations

import copy

import pytest
import torch
from hypothesis import given, settings, strategies as st
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives.utils import _vmap_func

from torchrl_vlearn.modules import ResidualBlock, stacked_forward


def residual_net(obs_dim: int, width: int = 8) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(obs_dim, width),
        ResidualBlock(width, expansion=2, activation=nn.ELU),
        nn.LayerNorm(width),
        nn.Linear(width, 1),
    )


NETWORKS = {
    "mlp": lambda d: ValueOperator(
        MLP(in_features=d, out_features=1, num_cells=[8, 8]), in_keys=["observation"]
    ),
    "layer_norm_mlp": lambda d: TensorDictModule(
        nn.Sequential(nn.Linear(d, 8), nn.LayerNorm(8), nn.SiLU(), nn.Linear(8, 1)),
        in_keys=["observation"],
        out_keys=["state_value"],
    ),
    "residual": lambda d: ValueOperator(residual_net(d), in_keys=["observation"]),
    "single_linear": lambda d: TensorDictModule(
        nn.Linear(d, 1), in_keys=["observation"], out_keys=["state_value"]
    ),
    "two_inputs": lambda d: ValueOperator(
        MLP(in_features=d + 2, out_features=1, num_cells=[8]),
        in_keys=["observation", "action"],
    ),
}


def ensemble(name: str, obs_dim: int, members: int, seed: int = 0):
    """``members`` differently initialised copies, and their stacked parameters."""
    torch.manual_seed(seed)
    net = NETWORKS[name](obs_dim).double()
    copies = [copy.deepcopy(net) for _ in range(members)]
    with torch.no_grad():
        for member in copies:
            for p in member.parameters():
                p.normal_(0.0, 0.5)  # LayerNorm affines too, so they are not identity
    params = TensorDict.from_modules(*copies, as_module=True)
    return net, copies, params


def inputs(batch_shape, obs_dim: int, seed: int = 1) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    shape = tuple(batch_shape)
    return TensorDict(
        observation=torch.randn(*shape, obs_dim, generator=g, dtype=torch.float64),
        action=torch.randn(*shape, 2, generator=g, dtype=torch.float64),
        batch_size=shape,
    )


@pytest.mark.parametrize("name", list(NETWORKS))
def test_stacked_forward_gives_each_members_own_output(name):
    net, copies, params = ensemble(name, obs_dim=5, members=3)
    data = inputs([4, 6], obs_dim=5)
    out = stacked_forward(net)(data, params)
    key = net.out_keys[0]
    expected = torch.stack([member(data.clone())[key] for member in copies])
    torch.testing.assert_close(out, expected, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("name", list(NETWORKS))
def test_stacked_forward_gradients_equal_vmapped_functional_call(name):
    net, _, params = ensemble(name, obs_dim=5, members=2)
    data = inputs([7], obs_dim=5)
    weights = torch.linspace(-1.0, 2.0, 7, dtype=torch.float64)
    vmapped = _vmap_func(net, (None, 0))

    def grads(values):
        (values.squeeze(-1).square() * weights).sum().backward()
        out = {k: p.grad.clone() for k, p in params.items(True, True)}
        for p in params.values(True, True):
            p.grad = None
        return out

    stacked = grads(stacked_forward(net)(data, params))
    reference = grads(vmapped(data.select(*net.in_keys), params).get(net.out_keys[0]))
    assert stacked.keys() == reference.keys()
    for key, grad in stacked.items():
        torch.testing.assert_close(grad, reference[key], rtol=1e-10, atol=1e-12)


@settings(max_examples=25, deadline=None)
@given(
    members=st.integers(1, 5),
    batch_shape=st.lists(st.integers(1, 4), min_size=0, max_size=3),
    obs_dim=st.integers(1, 6),
)
def test_stacked_forward_matches_members_for_any_batch_shape(
    members, batch_shape, obs_dim
):
    net, copies, params = ensemble("residual", obs_dim, members)
    data = inputs(batch_shape, obs_dim)
    out = stacked_forward(net)(data, params)
    assert out.shape == (members, *batch_shape, 1)
    expected = torch.stack([member(data.clone())["state_value"] for member in copies])
    torch.testing.assert_close(out, expected, rtol=1e-12, atol=1e-12)


class _Custom(nn.Module):
    def __init__(self):
        super().__init__()
        self.linear = nn.Linear(5, 1)

    def forward(self, x):
        return self.linear(x).exp()


@pytest.mark.parametrize(
    "module",
    [
        nn.Sequential(nn.Linear(5, 8), nn.Dropout(0.1), nn.Linear(8, 1)),
        nn.Sequential(nn.Linear(5, 8), nn.BatchNorm1d(8), nn.Linear(8, 1)),
        _Custom(),
        MLP(in_features=5, out_features=(1, 1), num_cells=[8]),
    ],
    ids=["dropout", "batch_norm", "custom_module", "reshaped_mlp_output"],
)
def test_stacked_forward_declines_layers_it_does_not_know(module):
    net = TensorDictModule(module, in_keys=["observation"], out_keys=["state_value"])
    assert stacked_forward(net) is None


def test_stacked_forward_declines_several_outputs_and_unconcatenated_inputs():
    two_outputs = TensorDictModule(
        nn.Linear(5, 2), in_keys=["observation"], out_keys=["a"]
    )
    two_outputs.out_keys = ["a", "b"]
    assert stacked_forward(two_outputs) is None
    two_inputs = TensorDictModule(
        nn.Linear(5, 1), in_keys=["observation", "action"], out_keys=["state_value"]
    )
    assert stacked_forward(two_inputs) is None
