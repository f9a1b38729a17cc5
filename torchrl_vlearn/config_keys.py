"""Dotted keys of a run's config (``loss.gamma``), shared by whatever compares two configs:
the sweep plot (:mod:`torchrl_vlearn.plot_sweep`) and the recipes' resume check."""

from __future__ import annotations

__all__ = ["flatten", "under"]


def flatten(cfg, prefix: str = "") -> dict[str, object]:
    """``{dotted key: leaf}`` of a nested dict (lists become tuples, so leaves hash)."""
    if not isinstance(cfg, dict):
        return {prefix: tuple(cfg) if isinstance(cfg, list) else cfg}
    leaves = {}
    for name, value in cfg.items():
        leaves.update(flatten(value, f"{prefix}.{name}" if prefix else name))
    return leaves


def under(key: str, prefixes) -> bool:
    """Whether ``key`` is one of ``prefixes`` or inside one (``loss.gamma`` is under ``loss``)."""
    return any(key == p or key.startswith(p + ".") for p in prefixes)
