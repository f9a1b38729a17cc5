"""Environments: dm_control, Gymnasium MuJoCo and MyoSuite behind one ``env`` config."""

from __future__ import annotations


from omegaconf import DictConfig
from torchrl.envs import (
    CatTensors,
    Compose,
    DoubleToFloat,
    EnvCreator,
    FrameSkipTransform,
    ParallelEnv,
    RewardSum,
    SerialEnv,
    StepCounter,
    TransformedEnv,
)

ENV_LIBRARIES = ("dm_control", "gymnasium", "myosuite")


def _dm_control_env(name: str, device: str, pixels: bool) -> TransformedEnv:
    from dm_control import suite
    from torchrl.envs import DMControlEnv

    domain, _, task = name.partition("-")
    valid = sorted(f"{d}-{t}" for d, t in suite.ALL_TASKS)
    if f"{domain}-{task}" not in valid:
        raise ValueError(
            f"env.name={name!r} is not a dm_control task; write it as 'domain-task', "
            f"one of: {', '.join(valid)}."
        )
    env = DMControlEnv(
        domain, task, device=device, from_pixels=pixels, pixels_only=False
    )
    # dm_control observations are a dict of float64 arrays: one float32 vector (SPEC §6).
    obs_keys = [k for k in env.observation_spec.keys() if k != "pixels"]
    return TransformedEnv(env, CatTensors(in_keys=obs_keys, out_key="observation"))


def _gym_env(name: str, device: str, prefix: str, pixels: bool) -> TransformedEnv:
    import gymnasium
    from torchrl.envs import GymEnv
    from torchrl.envs.libs.gym import set_gym_backend

    valid = sorted(
        k
        for k, spec in gymnasium.registry.items()
        if prefix in str(spec.entry_point).lower()
    )
    if name not in valid:
        raise ValueError(
            f"env.name={name!r} is not a registered {prefix} environment; one of: "
            f"{', '.join(valid)}."
        )
    with set_gym_backend("gymnasium"):
        return TransformedEnv(
            GymEnv(name, device=device, from_pixels=pixels, pixels_only=False)
        )


def _myosuite_env(name: str, device: str, pixels: bool) -> TransformedEnv:
    try:
        import myosuite  # noqa: F401  (importing registers the myo* gymnasium ids)
    except ImportError as err:
        raise ImportError(
            "env.library=myosuite needs MyoSuite: pip install -e '.[myosuite]' (it pins "
            "gymnasium<1.3, so use a separate environment if yours is newer)."
        ) from err
    return _gym_env(name, device, prefix="myosuite", pixels=pixels)


def _make_base_env(
    env_cfg: DictConfig, device: str, pixels: bool = False
) -> TransformedEnv:
    if env_cfg.library == "dm_control":
        return _dm_control_env(env_cfg.name, device, pixels)
    if env_cfg.library == "gymnasium":
        return _gym_env(env_cfg.name, device, prefix="mujoco", pixels=pixels)
    if env_cfg.library == "myosuite":
        return _myosuite_env(env_cfg.name, device, pixels)
    raise ValueError(
        f"env.library={env_cfg.library!r}; choose one of {list(ENV_LIBRARIES)}."
    )


def _make_single_env(
    env_cfg: DictConfig, device: str = "cpu", pixels: bool = False
) -> TransformedEnv:
    env = _make_base_env(env_cfg, device, pixels)
    # FrameSkip sums the reward over the repeated frames; StepCounter then counts policy
    # steps. Time limits arrive as `truncated` (never `terminated`).
    if env_cfg.action_repeat > 1:
        env.append_transform(FrameSkipTransform(env_cfg.action_repeat))
    env.append_transform(
        Compose(
            DoubleToFloat(),
            StepCounter(max_steps=env_cfg.get("max_episode_steps")),
            RewardSum(),
        )
    )
    return env


def make_environment(
    env_cfg: DictConfig,
    *,
    num_envs: int = 1,
    parallel: bool = False,
    device: str = "cpu",
    pixels: bool = False,
):
    """Build a (batched) environment from the ``env`` config group.

    Args:
        env_cfg: ``library`` (one of ``ENV_LIBRARIES``), ``name`` (``"domain-task"`` for
            dm_control, a registered id otherwise), ``action_repeat`` and optional
            ``max_episode_steps`` (policy steps).

    Keyword Args:
        num_envs: environments stepped as one batch. Defaults to ``1`` (no batch dim).
        parallel: one process per environment (``ParallelEnv``) instead of ``SerialEnv``.
            Defaults to ``False``.
        device: environment device. Defaults to ``"cpu"``.
        pixels: also render each step into ``"pixels"`` (``uint8``, ``[H, W, 3]``), for
            videos; the networks still read ``"observation"``. Defaults to ``False``.

    Raises:
        ValueError: unknown library or environment name; the message lists valid names.
    """
    if num_envs == 1:
        return _make_single_env(env_cfg, device, pixels)
    # Validate the name here, in this process, so the error does not come from a worker.
    _make_base_env(env_cfg, device).close()
    creator = EnvCreator(lambda: _make_single_env(env_cfg, device, pixels))
    batched = ParallelEnv if parallel else SerialEnv
    return batched(num_envs, creator)
