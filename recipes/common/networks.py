"""The actor and critic networks, built from the ``network`` config."""

from __future__ import annotations


import torch
from omegaconf import DictConfig, OmegaConf
from tensordict.nn import (
    AddStateIndependentNormalScale,
    InteractionType,
    NormalParamExtractor,
    TensorDictModule,
)
from torch import nn
from torchrl.modules import (
    IndependentNormal,
    ProbabilisticActor,
    TanhNormal,
    ValueOperator,
)
from torchrl_vlearn.modules import (
    ResidualBlock,
    RunningObservationNorm,
)

from recipes.common.options import require_bool

_ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU, "silu": nn.SiLU}
_DISTRIBUTIONS = ("tanh_normal", "normal")
_ARCHITECTURES = ("mlp", "residual")


def _mlp(in_features: int, out_features: int, net_cfg: DictConfig) -> nn.Sequential:
    if net_cfg.activation not in _ACTIVATIONS:
        raise ValueError(
            f"network.activation={net_cfg.activation!r}; choose one of "
            f"{sorted(_ACTIVATIONS)}."
        )
    architecture = net_cfg.get("architecture", "mlp")
    if architecture == "residual":
        return _residual_net(in_features, out_features, net_cfg)
    if architecture != "mlp":
        raise ValueError(
            f"network.architecture={architecture!r}; choose one of {list(_ARCHITECTURES)}."
        )
    layers: list[nn.Module] = []
    width = in_features
    for hidden in net_cfg.hidden_sizes:
        layers.append(nn.Linear(width, hidden))
        if net_cfg.layer_norm:
            layers.append(nn.LayerNorm(hidden))
        layers.append(_ACTIVATIONS[net_cfg.activation]())
        width = hidden
    layers.append(nn.Linear(width, out_features))
    return nn.Sequential(*layers)


def _residual_net(
    in_features: int, out_features: int, net_cfg: DictConfig
) -> nn.Sequential:
    """SimBa-style: linear embedding, one pre-LN residual block per ``hidden_sizes``
    entry, a final LayerNorm, a linear head. The residual path keeps the embedding's
    scale, and the LayerNorms keep the features bounded as inputs drift."""
    widths = set(net_cfg.hidden_sizes)
    if len(widths) != 1:
        raise ValueError(
            f"network.architecture=residual needs equal widths (one residual block per "
            f"entry), got {list(net_cfg.hidden_sizes)} in network.hidden_sizes (or, for "
            "the critics, network.critic_hidden_sizes where set); write e.g. "
            "[256, 256] for two blocks of width 256."
        )
    (width,) = widths
    activation = _ACTIVATIONS[net_cfg.activation]
    expansion = net_cfg.get("residual_expansion", 4)
    return nn.Sequential(
        nn.Linear(in_features, width),
        *(ResidualBlock(width, expansion, activation) for _ in net_cfg.hidden_sizes),
        nn.LayerNorm(width),
        nn.Linear(width, out_features),
    )


def make_actor(net_cfg: DictConfig, obs_dim: int, action_spec) -> ProbabilisticActor:
    """Gaussian policy ``observation -> (loc, scale) -> action``, with ``action_log_prob``.

    ``network.distribution`` is ``"tanh_normal"`` (squashed into the action box, TorchRL's
    SAC default) or ``"normal"`` (unbounded; the simulator clamps the control). The std is
    an output of the network, or with ``network.state_dependent_std=false`` one learned
    parameter per action dimension; both start at ``network.default_policy_scale``.
    """
    if net_cfg.distribution not in _DISTRIBUTIONS:
        raise ValueError(
            f"network.distribution={net_cfg.distribution!r}; choose one of "
            f"{list(_DISTRIBUTIONS)}."
        )
    act_dim = action_spec.shape[-1]
    scale = {
        "scale_mapping": f"biased_softplus_{net_cfg.default_policy_scale}",
        "scale_lb": net_cfg.scale_lb,
    }
    state_dependent = require_bool(
        "network.state_dependent_std",
        net_cfg.get("state_dependent_std", True),
        "true (the actor outputs the std) or false (one learned std per action "
        "dimension)",
    )
    if state_dependent:
        out_dim, to_loc_scale = 2 * act_dim, NormalParamExtractor(**scale)
    else:  # the network outputs the mean; one learned std per dimension (PPO's choice)
        out_dim, to_loc_scale = act_dim, AddStateIndependentNormalScale(
            act_dim, **scale
        )
    net = nn.Sequential(_mlp(obs_dim, out_dim, net_cfg), to_loc_scale)
    if net_cfg.distribution == "tanh_normal":
        dist_class = TanhNormal
        dist_kwargs = {
            "low": action_spec.space.low,
            "high": action_spec.space.high,
            "tanh_loc": False,
        }
    else:
        dist_class, dist_kwargs = IndependentNormal, {}
    return ProbabilisticActor(
        TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=action_spec,
        distribution_class=dist_class,
        distribution_kwargs=dist_kwargs,
        return_log_prob=True,
        default_interaction_type=InteractionType.RANDOM,
    )


class _ConcatInputs(nn.Module):
    """Concatenate the inputs along the last dim, then apply ``net``: ``Q(s, a)``."""

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat(inputs, dim=-1))


def _critic_network_config(net_cfg: DictConfig) -> DictConfig:
    """``net_cfg`` with ``hidden_sizes`` replaced by ``critic_hidden_sizes`` where set."""
    critic_sizes = net_cfg.get("critic_hidden_sizes")
    if critic_sizes is None:
        return net_cfg
    if not OmegaConf.is_list(critic_sizes) and not isinstance(
        critic_sizes, (list, tuple)
    ):
        raise ValueError(
            f"network.critic_hidden_sizes={critic_sizes!r}: expected a list of widths "
            "such as [256,256], or null for the actor's network.hidden_sizes."
        )
    if len(critic_sizes) == 0:
        raise ValueError(
            "network.critic_hidden_sizes=[]: expected at least one width, or null for "
            "the actor's network.hidden_sizes."
        )
    return OmegaConf.merge(net_cfg, {"hidden_sizes": list(critic_sizes)})


def make_critic(
    net_cfg: DictConfig, obs_dim: int, action_dim: int | None = None
) -> ValueOperator:
    """State-value ``V(s)`` (``action_dim=None``, writes ``state_value``) or ``Q(s, a)``.

    ``Q`` reads ``observation`` and ``action`` and writes ``state_action_value``. The
    widths are ``network.critic_hidden_sizes`` where set, else the actor's
    ``network.hidden_sizes`` (SimBa and BRO scale the critic, not the actor).
    """
    net_cfg = _critic_network_config(net_cfg)
    if action_dim is None:
        return ValueOperator(_mlp(obs_dim, 1, net_cfg), in_keys=["observation"])
    net = _ConcatInputs(_mlp(obs_dim + action_dim, 1, net_cfg))
    return ValueOperator(net, in_keys=["observation", "action"])


def make_observation_norm(
    net_cfg: DictConfig, obs_dim: int, device="cpu"
) -> RunningObservationNorm | None:
    """``network.observation_norm``: running statistics every network input is normalised
    with (SimBa's RSNorm), or ``None`` when it is off; the replay buffer keeps raw
    observations."""
    if not require_bool(
        "network.observation_norm",
        net_cfg.get("observation_norm", False),
        "true (normalise every network input with running statistics) or false",
    ):
        return None
    return RunningObservationNorm(obs_dim).to(device)
