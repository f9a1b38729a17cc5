"""One evaluation episode rendered to a video file (GIF, or MP4 with imageio's ffmpeg)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type

from recipes.common.envs import make_environment

VIDEO_SUFFIXES = (".gif", ".mp4")


class RenderError(RuntimeError):
    """MuJoCo has no OpenGL backend to render with on this machine."""


def check_video_path(path: str | Path) -> Path:
    """``path`` as a ``Path``, if it names a video format this module writes."""
    path = Path(path)
    if path.suffix.lower() not in VIDEO_SUFFIXES:
        raise ValueError(
            f"video path {str(path)!r}: expected a name ending in one of "
            f"{list(VIDEO_SUFFIXES)} (GIF needs nothing more; MP4 needs imageio's "
            "ffmpeg: pip install -e '.[video]')."
        )
    return path


def _pixel_env(env_cfg: DictConfig):
    try:
        return make_environment(env_cfg, pixels=True)
    except Exception as err:  # each library and GL backend fails in its own way
        backend = os.environ.get("MUJOCO_GL", "unset")
        raise RenderError(
            f"could not render env.name={env_cfg.name!r} (MUJOCO_GL={backend}): {err}. "
            "MuJoCo renders off-screen with MUJOCO_GL=egl (a GPU driver or Mesa's libEGL) "
            "or MUJOCO_GL=osmesa (libOSMesa); install one and set MUJOCO_GL before "
            "running."
        ) from err


def real_time_fps(env, action_repeat: int) -> float | None:
    """Policy steps per second of simulated time, or ``None`` if the env does not say."""
    base = getattr(env, "base_env", env)
    inner = getattr(base, "_env", None)
    if hasattr(inner, "control_timestep"):  # dm_control
        dt = inner.control_timestep()
    else:  # gymnasium MuJoCo environments
        dt = getattr(getattr(inner, "unwrapped", None), "dt", None)
    return None if not dt else 1.0 / (dt * action_repeat)


def record_episode(
    env_cfg: DictConfig, policy: nn.Module | None, *, seed: int, max_steps: int
) -> tuple[np.ndarray, float, float | None]:
    """Play one deterministic episode of ``policy`` and render every policy step.

    The environment is the run's own (``make_environment(env_cfg)``, seeded with ``seed``),
    rendering as it goes, so the episode is the one an evaluation env seeded alike
    plays first.

    Returns:
        The frames (``uint8``, ``[steps + 1, H, W, 3]``, the reset state first), the
        episode's return, and its real-time frame rate (``None`` if unknown).

    Raises:
        RenderError: MuJoCo cannot render here; the message says which backend to set.
    """
    env = _pixel_env(env_cfg)
    try:
        env.set_seed(seed)
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            rollout = env.rollout(max_steps, policy, break_when_any_done=True)
        fps = real_time_fps(env, env_cfg.action_repeat)
    finally:
        env.close()
    frames = torch.cat([rollout["pixels"][:1], rollout["next", "pixels"]])
    return frames.numpy(), float(rollout["next", "reward"].sum()), fps


def write_video(path: str | Path, frames: np.ndarray, fps: float) -> Path:
    """Write ``frames`` (``uint8``, ``[T, H, W, 3]``) to ``path``, a ``.gif`` or ``.mp4``."""
    path = check_video_path(path)
    if not fps > 0:
        raise ValueError(f"fps={fps}: expected a positive frame rate.")
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".gif":
        from PIL import Image  # Pillow comes with matplotlib

        images = [Image.fromarray(frame) for frame in frames]
        # GIF frame times are in hundredths of a second
        duration = max(10, round(1000 / fps / 10) * 10)
        images[0].save(
            path, save_all=True, append_images=images[1:], duration=duration, loop=0
        )
        return path
    try:
        import imageio.v2 as imageio

        imageio.mimwrite(path, list(frames), fps=fps, macro_block_size=1)
    except (ImportError, ValueError, RuntimeError) as err:
        raise ValueError(
            f"could not write {str(path)!r}: MP4 needs imageio with ffmpeg (pip install "
            f"-e '.[video]', i.e. imageio[ffmpeg]); or write a .gif. ({err})"
        ) from err
    return path
