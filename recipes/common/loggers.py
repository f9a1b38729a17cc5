"""Loggers through ``torchrl.record.loggers``: csv, W&B, TensorBoard or none."""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig, OmegaConf
from torchrl.record.loggers import CSVLogger, Logger, TensorboardLogger, WandbLogger

_LOGGERS = ("csv", "wandb", "tensorboard", "none")


def make_logger(
    cfg: DictConfig, run_dir: Path, wandb_id: str | None = None
) -> Logger | None:
    """One of TorchRL's loggers, writing under ``run_dir``.

    ``csv`` writes ``run_dir/scalars/<metric>.csv`` (``step,value`` rows, step = frames).
    ``wandb`` honours ``WANDB_MODE`` and ``logger.wandb.mode`` (``online``/``offline``),
    with project, entity, group, tags and run name from the config.
    """
    backend = cfg.logger.backend or "none"
    if backend not in _LOGGERS:
        raise ValueError(f"logger.backend={backend!r}; choose one of {list(_LOGGERS)}.")
    if backend == "none":
        return None
    if backend == "csv":
        return CSVLogger(exp_name=run_dir.name, log_dir=str(run_dir.parent))
    if backend == "tensorboard":
        return TensorboardLogger(exp_name=run_dir.name, log_dir=str(run_dir.parent))
    w = cfg.logger.wandb
    kwargs = {
        "entity": w.entity,
        "group": w.group,
        "tags": list(w.tags or []),
        "config": OmegaConf.to_container(cfg, resolve=True),
    }
    if w.mode:
        kwargs["mode"] = w.mode
    return WandbLogger(
        exp_name=w.name or run_dir.name,
        save_dir=str(run_dir),
        project=w.project,
        id=wandb_id,
        log_env_packages=False,
        **kwargs,
    )
