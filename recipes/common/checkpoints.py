"""Atomic checkpoints, versioned, with clear errors on a wrong or old file."""

from __future__ import annotations

import os
import random
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf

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
