"""What a run was made with: package versions, Python, platform and the repository's commit.

Written next to ``config.yaml`` because a seed reproduces only on the same software: a
200k-frame SAC run rerun on the same code and seed, but in a reinstalled environment, did
not reproduce (docs/RESULTS.md, "SAC with fast's network on dog-stand at 200k frames"), and
nobody could say which package had changed.
"""

from __future__ import annotations

import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import torch
import yaml

# The distributions whose builds decide a run's numbers: the learning stack, the simulators
# and the array library under both.
PACKAGES = (
    "torch",
    "torchrl",
    "tensordict",
    "numpy",
    "mujoco",
    "dm_control",
    "gymnasium",
    "myosuite",
    "hydra-core",
)

_REPO = Path(__file__).resolve().parents[2]


def _version(package: str) -> str | None:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return None


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(
            ["git", "-C", str(_REPO), *args],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip()


def provenance() -> dict:
    """Versions (``None``: not installed), interpreter, platform, threads, the GPU if any,
    and the git commit (``None`` outside a git checkout; ``git_dirty`` when tracked files
    have local changes)."""
    status = _git("status", "--porcelain", "--untracked-files=no")
    return {
        "packages": {name: _version(name) for name in PACKAGES},
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "torch_threads": torch.get_num_threads(),
        "torch_cuda_build": torch.version.cuda,  # what torch was built for, not what ran
        "cuda_device": (
            torch.cuda.get_device_name() if torch.cuda.is_available() else None
        ),
        "git_commit": _git("rev-parse", "HEAD"),
        "git_dirty": None if status is None else bool(status),
    }


def write_provenance(path: Path) -> None:
    """Write :func:`provenance` to ``path`` as YAML."""
    path.write_text(yaml.safe_dump(provenance(), sort_keys=False))
