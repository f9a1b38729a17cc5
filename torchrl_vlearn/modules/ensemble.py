"""An ensemble of same-shaped networks evaluated by batched matmuls over stacked parameters.

TorchRL's losses evaluate critic ensembles with :func:`torch.vmap` over a functional call
(``torchrl.objectives.utils._vmap_func``). That is generic, but on a CPU at replay-batch
sizes it costs about as much again as the matmuls it batches: every call swaps the
parameters into the module, and under ``vmap`` a linear layer becomes a batched matmul
followed by a separate broadcast add of the bias. For the networks a critic is usually
built from, :func:`stacked_forward` compiles the module once into a plain function that
runs each linear layer as one ``baddbmm`` over the ensemble (bias add fused), with the
same parameters and the same gradients; anything it does not recognise makes it return
``None`` and the caller keeps ``vmap``.

Recognised: :class:`torch.nn.Linear`, :class:`torch.nn.LayerNorm`, parameter-free
elementwise activations, :class:`torch.nn.Sequential` (TorchRL's
:class:`~torchrl.modules.MLP` included, whose several inputs are concatenated), and
:class:`ResidualBlock`.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn, Tensor
from torchrl.modules import MLP, ValueOperator

__all__ = ["ResidualBlock", "stacked_forward"]

# Parameter-free and elementwise: applying them to [N, batch, features] is the same as
# applying them member by member.
_ELEMENTWISE = (
    nn.ELU,
    nn.GELU,
    nn.Identity,
    nn.LeakyReLU,
    nn.Mish,
    nn.ReLU,
    nn.SELU,
    nn.SiLU,
    nn.Sigmoid,
    nn.Softplus,
    nn.Tanh,
)

# (stacked parameters of this module or None, hidden [N, M, features]) -> hidden
_Layer = Callable[[TensorDictBase, Tensor], Tensor]


class ResidualBlock(nn.Module):
    """``x + W2 act(W1 LayerNorm(x))``, ``W1`` widening by ``expansion`` (SimBa's block).

    Examples:
        >>> block = ResidualBlock(8, expansion=4, activation=torch.nn.ReLU)
        >>> block(torch.zeros(3, 8)).shape
        torch.Size([3, 8])
    """

    def __init__(self, width: int, expansion: int, activation: type[nn.Module]):
        super().__init__()
        self.body = nn.Sequential(
            nn.LayerNorm(width),
            nn.Linear(width, expansion * width),
            activation(),
            nn.Linear(expansion * width, width),
        )

    def forward(self, x: Tensor) -> Tensor:
        return x + self.body(x)


def _linear(params: TensorDictBase, h: Tensor) -> Tensor:
    weight, bias = params.get("weight"), params.get("bias", None)
    if bias is None:
        return torch.bmm(h, weight.mT)
    return torch.baddbmm(bias.unsqueeze(-2), h, weight.mT)


def _layer_norm(module: nn.LayerNorm) -> _Layer:
    shape, eps = module.normalized_shape, module.eps

    def layer_norm(params: TensorDictBase, h: Tensor) -> Tensor:
        h = F.layer_norm(h, shape, eps=eps)
        if params is None:  # elementwise_affine=False
            return h
        weight, bias = params.get("weight"), params.get("bias", None)
        if bias is None:
            return h * weight.unsqueeze(-2)
        return torch.addcmul(bias.unsqueeze(-2), h, weight.unsqueeze(-2))

    return layer_norm


def _sequential(module: nn.Sequential) -> _Layer | None:
    layers = []
    for name, child in module.named_children():
        layer = _compile(child)
        if layer is None:
            return None
        layers.append((name, layer))

    def sequential(params: TensorDictBase, h: Tensor) -> Tensor:
        for name, layer in layers:
            h = layer(params.get(name, None), h)
        return h

    return sequential


def _residual(module: ResidualBlock) -> _Layer | None:
    body = _compile(module.body)
    if body is None:
        return None
    return lambda params, h: h + body(params.get("body"), h)


def _compile(module: nn.Module) -> _Layer | None:
    if type(module) in _ELEMENTWISE:
        return lambda params, h: module(h)
    if type(module) is nn.Linear:
        return _linear
    if type(module) is nn.LayerNorm:
        return _layer_norm(module) if len(module.normalized_shape) == 1 else None
    if type(module) is ResidualBlock:
        return _residual(module)
    if type(module) is nn.Sequential or (
        type(module) is MLP and not module._reshape_out
    ):
        return _sequential(module)
    return None


def stacked_forward(
    module: TensorDictModule,
) -> Callable[[TensorDictBase, TensorDictBase], Tensor] | None:
    """A function ``(inputs, params) -> output`` evaluating ``module`` for every member
    of an ensemble, or ``None`` if ``module`` has a part it does not recognise.

    Args:
        module: a :class:`~tensordict.nn.TensorDictModule` with one output, whose
            ``module`` is built only of the layers listed in this file's docstring.
            Several ``in_keys`` are concatenated along the last dimension, as
            :class:`~torchrl.modules.MLP` does.

    Returns:
        ``forward(inputs, params)``: ``inputs`` a tensordict holding ``module.in_keys``
        with batch shape ``[*batch]``; ``params`` the stacked parameters, batch shape
        ``[N]``, as :meth:`TensorDictParams.from_module
        <tensordict.nn.TensorDictParams>` lays them out (``params["module", ...]``);
        the output has shape ``[N, *batch, features]``. Gradients reach ``params``.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl.modules import ValueOperator
        >>> net = ValueOperator(MLP(in_features=3, out_features=1, num_cells=[8]),
        ...                     in_keys=["observation"])
        >>> params = TensorDict.from_modules(net, net)  # two members, shape [2]
        >>> forward = stacked_forward(net)
        >>> forward(TensorDict(observation=torch.randn(5, 3), batch_size=[5]),
        ...         params).shape
        torch.Size([2, 5, 1])
    """
    if type(module) not in (TensorDictModule, ValueOperator):
        return None
    if len(module.out_keys) != 1:
        return None
    net = module.module
    if len(module.in_keys) > 1 and type(net) is not MLP:
        return None  # only TorchRL's MLP concatenates several inputs itself
    body = _compile(net)
    if body is None:
        return None
    in_keys = list(module.in_keys)

    def forward(inputs: TensorDictBase, params: TensorDictBase) -> Tensor:
        x = [inputs.get(key) for key in in_keys]
        x = x[0] if len(x) == 1 else torch.cat(x, -1)
        batch, members = x.shape[:-1], params.shape[0]
        h = x.reshape(1, -1, x.shape[-1]).expand(members, -1, -1)
        out = body(params.get("module"), h)
        return out.reshape(members, *batch, out.shape[-1])

    return forward

