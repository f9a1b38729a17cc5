"""Evaluate a trained run's policy from its last checkpoint, and optionally watch it.

    python -m recipes.evaluate runs/<run>                      # 10 deterministic episodes
    python -m recipes.evaluate runs/<run> --video policy.gif   # and a video of the first

Works on any run directory the Vlearn and SAC recipes wrote, finished or interrupted
(``checkpoints/last.pt``; its config says which recipe and task). The policy acts as the
run's own evaluations do: deterministically, Vlearn with the projected policy's mean. The
video is the first episode again, rendered (the same seed, so the same episode: its return
is printed beside the first episode's); GIF needs nothing more, MP4 needs imageio's ffmpeg
(``pip install -e ".[video]"``). Rendering off-screen needs an OpenGL backend for MuJoCo
(``MUJOCO_GL=egl`` or ``osmesa``).
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np
import torch

from recipes.common import evaluate, make_environment
from recipes.common.trained import load_trained_run
from recipes.common.video import (
    RenderError,
    check_video_path,
    record_episode,
    write_video,
)

DEFAULT_FPS = 30.0  # for environments that do not give their time step


def _last_evaluation(run_dir: Path) -> dict | None:
    path = run_dir / "eval.csv"
    if not path.exists():
        return None
    with open(path) as f:
        rows = list(csv.DictReader(f))
    return rows[-1] if rows else None


def evaluate_run(
    run_dir: str | Path,
    *,
    episodes: int = 10,
    seed: int | None = None,
    video: str | Path | None = None,
    fps: float | None = None,
) -> dict:
    """Returns of ``episodes`` deterministic episodes of ``run_dir``'s last checkpoint.

    Args:
        run_dir: a run directory the recipes wrote.
        episodes: evaluation episodes. Defaults to ``10``.
        seed: the evaluation environment's seed. Defaults to the run's own evaluation
            seed (its training seed + 10000).
        video: also write the first episode, rendered, to this ``.gif`` or ``.mp4``.
        fps: the video's frame rate. Defaults to real time where the environment gives
            its time step, else 30.

    Returns:
        ``task``, ``algorithm``, ``frames`` (trained), ``returns``, ``mean``, ``std`` and,
        with ``video``, ``video`` (its path), ``video_return`` and ``video_frames``.
    """
    if episodes < 1:
        raise ValueError(f"episodes={episodes}: expected at least 1.")
    if video is not None:
        video = check_video_path(video)  # before the checkpoint is loaded
    run = load_trained_run(run_dir)
    cfg = run.cfg
    seed = cfg.seed + 10_000 if seed is None else seed
    policy = run.eval_policy
    env = make_environment(cfg.env)
    env.set_seed(seed)
    returns = evaluate(
        env, policy, episodes=episodes, max_steps=cfg.eval.max_episode_steps
    )
    env.close()
    out = {
        "task": cfg.env.name,
        "algorithm": cfg.algorithm,
        "frames": run.frames,
        "returns": returns,
        "mean": float(np.mean(returns)),
        "std": float(np.std(returns)),
    }
    if video is not None:
        frames, episode_return, real_time = record_episode(
            cfg.env, policy, seed=seed, max_steps=cfg.eval.max_episode_steps
        )
        rate = fps or real_time or DEFAULT_FPS
        out["video"] = write_video(video, frames, rate)
        out["video_return"] = episode_return
        out["video_frames"] = len(frames)
        out["video_fps"] = rate
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__.splitlines()[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("run_dir", type=Path, help="a run directory the recipes wrote")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument(
        "--seed", type=int, default=None, help="default: the run's evaluation seed"
    )
    parser.add_argument("--video", type=Path, default=None, help="a .gif or .mp4 path")
    parser.add_argument(
        "--fps", type=float, default=None, help="video frame rate (default: real time)"
    )
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    try:
        out = evaluate_run(
            args.run_dir,
            episodes=args.episodes,
            seed=args.seed,
            video=args.video,
            fps=args.fps,
        )
    except (FileNotFoundError, ValueError, RenderError) as err:
        parser.error(str(err))
    print(
        f"{args.run_dir}: {out['algorithm']} on {out['task']}, checkpoint at "
        f"{out['frames']} frames"
    )
    returns = out["returns"]
    print(
        f"  return over {len(returns)} episodes: {out['mean']:.1f} ± {out['std']:.1f} "
        f"(min {min(returns):.1f}, max {max(returns):.1f})"
    )
    last = _last_evaluation(args.run_dir)
    if last is not None:
        print(
            f"  the run's last evaluation: {float(last['return_mean']):.1f} at "
            f"{last['frames']} frames ({last['episodes']} episodes)"
        )
    if "video" in out:
        print(
            f"  video: {out['video']} ({out['video_frames']} frames at "
            f"{out['video_fps']:.0f} fps; its return {out['video_return']:.1f}, the "
            f"first episode's {returns[0]:.1f})"
        )
    return out


if __name__ == "__main__":
    main()
