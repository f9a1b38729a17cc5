"""Atomic checkpoints, versioned, with clear errors on a wrong or old file."""

from __future__ import annotations

import os
import random
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from torchrl_vlearn.config_keys import flatten, under

CHECKPOINT_VERSION = 1


class CheckpointError(RuntimeError):
    """A checkpoint cannot be read, or does not match the run that tries to resume it."""


def save_checkpoint(path: Path, state: dict) -> None:
    """Write ``state`` atomically: a temporary file in the same directory, then rename.

    A run killed mid-write leaves the previous checkpoint intact.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        torch.save(state, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def load_checkpoint(path: str | Path, *, algorithm: str) -> dict:
    """Read a checkpoint written by :func:`save_checkpoint` for ``algorithm``.

    Checkpoints are pickles (they hold RNG states and the replay buffer): load only
    files you wrote.

    Raises:
        CheckpointError: missing, unreadable or truncated file, another format version, or
            another algorithm. Never a silent fresh start.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"resume={str(path)!r}: no such checkpoint file.")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # torch raises several types for a damaged zip/pickle
        raise CheckpointError(
            f"resume={str(path)!r} is corrupt or not a checkpoint ({type(err).__name__}: "
            f"{err}). Point resume= at an intact checkpoint, or drop it to start afresh."
        ) from err
    if not isinstance(state, dict) or state.get("version") != CHECKPOINT_VERSION:
        found = (
            state.get("version") if isinstance(state, dict) else type(state).__name__
        )
        raise CheckpointError(
            f"resume={str(path)!r} has checkpoint version {found!r}; this harness reads "
            f"version {CHECKPOINT_VERSION}."
        )
    if state["algorithm"] != algorithm:
        raise CheckpointError(
            f"resume={str(path)!r} was written by the {state['algorithm']!r} recipe; "
            f"resume it with recipes/{state['algorithm']}/train.py, not {algorithm!r}."
        )
    return state


def last_checkpoint_path(run_dir: str | Path) -> Path:
    """Where the training loop keeps a run directory's latest checkpoint."""
    return Path(run_dir) / "checkpoints" / "last.pt"


def load_run_checkpoint(run_dir: str | Path) -> tuple[Path, dict]:
    """The last checkpoint of a run directory the recipes wrote, and its path.

    The run's ``config.yaml`` names its recipe; the checkpoint is checked against it
    (:func:`load_checkpoint`).

    Raises:
        FileNotFoundError: ``run_dir`` holds no ``checkpoints/last.pt``.
        CheckpointError: as :func:`load_checkpoint`.
    """
    path = last_checkpoint_path(run_dir)
    if not path.exists():
        raise FileNotFoundError(
            f"{path} does not exist: expected a run directory written by the recipes "
            "(they keep a checkpoint in <run>/checkpoints/last.pt)."
        )
    algorithm = OmegaConf.load(Path(run_dir) / "config.yaml").algorithm
    return path, load_checkpoint(path, algorithm=algorithm)


def load_module_state(name: str, module, state: dict, path) -> None:
    try:
        module.load_state_dict(state)
    except (RuntimeError, KeyError, ValueError) as err:
        raise CheckpointError(
            f"resume={str(path)!r}: the saved {name} does not fit this config "
            f"(different network sizes, env or loss options?): {err}"
        ) from err


def rng_state() -> dict:
    return {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
    }


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


# What may change when a run is resumed: where it runs, how long, how it logs and saves.
# Everything else defines the run; a resume launched with other values (a preset that
# changed since, a forgotten override) would continue it silently as another experiment.
RESUME_MAY_CHANGE = (
    "resume",
    "resume_allow_changes",
    "algorithm",  # the label; load_checkpoint already matches it
    "collector.total_frames",
    "collector.device",
    "replay_buffer.device",
    "device",
    "num_threads",
    "flush_denormal",
    "compile",
    "logger",
    "checkpoint",
)


def check_resume_config(
    saved: dict | None, cfg: DictConfig, path, defaults: dict | None = None
) -> None:
    """Refuse a resume whose config differs from the run's, naming each key.

    ``saved`` is the config the checkpoint was written under; ``cfg`` the launching one.
    Keys in :data:`RESUME_MAY_CHANGE` and in ``cfg.resume_allow_changes`` may differ. A key
    the checkpoint predates (an option added since) is compared with ``defaults``, the
    recipe's own ``config.yaml``: new options default to the behaviour before them, so that
    is what the run trained with; without ``defaults`` such keys are not compared.

    Raises:
        CheckpointError: some keys differ; the message gives the run's values to resume
            with, and ``resume_allow_changes`` to change them on purpose.
        ValueError: ``resume_allow_changes`` is not a list of option names.
    """
    launched = flatten(OmegaConf.to_container(cfg, resolve=True))
    allowed = cfg.get("resume_allow_changes") or []
    if not OmegaConf.is_list(allowed) and not isinstance(allowed, list):
        raise ValueError(
            f"resume_allow_changes={allowed!r}: expected a list of option names, "
            "e.g. [optim.actor_lr]."
        )
    unknown = [k for k in allowed if not any(under(key, (k,)) for key in launched)]
    if unknown:
        raise ValueError(
            f"resume_allow_changes names {', '.join(map(str, unknown))}: not options of "
            "this recipe (a dotted key such as optim.actor_lr or a section such as loss)."
        )
    if saved is None:  # a checkpoint older than configs in checkpoints
        return
    saved = flatten(saved)
    fallback = flatten(defaults) if defaults else {}
    changed = []
    for key, value in launched.items():
        if under(key, RESUME_MAY_CHANGE) or under(key, allowed):
            continue
        if key in saved:
            was, origin = saved[key], "the run"
        elif key in fallback:
            was, origin = fallback[key], "the run (its default: the run predates it)"
        else:
            continue
        if was != value:
            changed.append((key, was, value, origin))
    if changed:
        lines = "\n".join(
            f"  {key}: {_yaml(was)} in {origin}, {_yaml(now)} now"
            for key, was, now, origin in changed
        )
        keep = " ".join(f"{key}={_yaml(was)}" for key, was, _, _ in changed)
        keys = ",".join(key for key, *_ in changed)
        raise CheckpointError(
            f"resume={str(path)!r}: this launch differs from the run it resumes in "
            f"{len(changed)} option(s):\n{lines}\nA resume continues the same run: resume "
            f"with {keep}, or change them on purpose with resume_allow_changes=[{keys}]."
        )


def _yaml(value) -> str:
    """A value as it is written on hydra's command line."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, (list, tuple)):  # flatten gives lists as tuples
        return "[" + ",".join(_yaml(v) for v in value) + "]"
    return str(value)
