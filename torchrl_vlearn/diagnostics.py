"""What limits the actor, over training: a grid of Vlearn's diagnostics per method.

Usage::

    python -m torchrl_vlearn.diagnostics results/learning/vlearn*_dog-stand_* \\
        --out docs/figures/dog_stand_diagnostics.png

Reads the CSV scalars of recipe run directories (``logger.backend=csv``): the importance
weights (mean, effective sample size as a fraction of the batch, fraction clipped at
``ratio_clip``), the trust region (fraction of states where the mean / covariance bound
binds, ``KL(projected, old)``), the advantage's signal-to-noise ratio over the batch
(``|mean| / std``), the policy's entropy (its pre-squash Gaussian's) and the collected
actions' (``-log pi`` after the squash, what SAC logs as its entropy), and the critic: its
error against Monte-Carlo returns on evaluation episodes, its mean value and the
ensemble's spread (what a min over the ensemble subtracts at every bootstrap); and, where a
run adapts the ensemble's pessimism (``loss.ensemble_pessimism_rate``), its β and the
critic's error on training episodes. Per method: the mean over seeds (line) and the range
(band), smoothed over a few logging steps. A markdown table of each panel's value at the
start of learning and at the end goes next to the figure.

``--window 80000 100000`` adds a second table: each run's mean of every panel over the logged
steps in that frame window, one row per run — the numbers a results page quotes per seed::

    python -m torchrl_vlearn.diagnostics docs/data/learning_runs/learning/vlearn-fast-clam-sistd_cheetah-run_s* \
        --window 80000 100000 --out results/cheetah_diagnostics.png
"""

from __future__ import annotations

import argparse
import csv
from collections import defaultdict
from pathlib import Path

import numpy as np

from torchrl_vlearn.plot import find_runs, method_label, save_figure

__all__ = ["PANELS", "main", "read_diagnostics", "window_means"]

# panel title -> (scalar file(s) under scalars/, how to combine them)
PANELS = {
    "importance weight mean": ("train/importance_weight_mean",),
    "ESS / batch": ("train/ess",),
    "clip fraction": ("train/clip_fraction",),
    "mean bound active": ("train/mean_bound_active",),
    "cov bound active": ("train/cov_bound_active",),
    "entropy bound active": ("train/entropy_bound_active",),
    "KL(projected to old)": ("train/kl_projected_old",),
    "advantage SNR: abs(mean) / std": ("train/advantage_mean", "train/advantage_std"),
    "policy entropy": ("train/entropy",),
    # -log pi of the collected actions, after the squash: SAC's train/entropy measure
    "behaviour entropy (action space)": ("train/behaviour_entropy",),
    "value error (V - MC return)": ("eval/value_error",),
    "value mean V(s)": ("train/value_mean",),
    "ensemble spread max V - min V": ("train/value_spread",),
    # with loss.ensemble_pessimism_rate > 0 only (AdaptivePessimism)
    "value error on training episodes": ("train/episode_value_error",),
    "ensemble pessimism beta": ("train/ensemble_pessimism",),
}


def _read(run_dir: Path, name: str) -> tuple[np.ndarray, np.ndarray] | None:
    path = run_dir / "scalars" / f"{name}.csv"
    if not path.exists():
        return None
    with open(path) as f:
        # a resumed run may log a step twice: keep the last value
        by_step = {int(step): float(value) for step, value in csv.reader(f)}
    steps = np.array(sorted(by_step))
    return steps, np.array([by_step[s] for s in steps])


def read_diagnostics(run_dir: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``{panel: (frames, values)}`` for the panels this run logged."""
    out = {}
    for panel, names in PANELS.items():
        series = [_read(run_dir, n) for n in names]
        if any(s is None for s in series):
            continue
        if len(series) == 1:
            out[panel] = series[0]
        else:  # signal-to-noise: |mean| / std on the steps both were logged
            (steps, mean), (steps_std, std) = series
            common = np.intersect1d(steps, steps_std)
            mean = mean[np.searchsorted(steps, common)]
            std = std[np.searchsorted(steps_std, common)]
            out[panel] = common, np.abs(mean) / np.maximum(std, 1e-12)
    return out


def window_means(
    diagnostics: dict[str, tuple[np.ndarray, np.ndarray]], start: float, end: float
) -> dict[str, float]:
    """Each panel's mean over its logged steps with ``start <= frames <= end``.

    A panel with no step in the window is left out, rather than reported as a NaN.
    """
    if not start < end:
        raise ValueError(f"a window needs START < END (--window START END), got {start:g} {end:g}")
    means = {}
    for panel, (frames, values) in diagnostics.items():
        inside = (frames >= start) & (frames <= end)
        if inside.any():
            means[panel] = float(values[inside].mean())
    return means


def _window_table(runs: list[tuple[str, str, str, dict]], start: float, end: float) -> list[str]:
    """One row per run, one column per panel that any run logged in the window."""
    rows = [(task, method, name, window_means(d, start, end)) for task, method, name, d in runs]
    panels = [p for p in PANELS if any(p in means for *_, means in rows)]
    if not panels:
        raise ValueError(
            f"No run logged a diagnostic between {start:g} and {end:g} frames: "
            "pick a --window inside the runs' training."
        )
    table = [
        f"Mean over frames {start:g}–{end:g}, per run:",
        "",
        "| task | method | run | " + " | ".join(panels) + " |",
        "|---|---|---|" + "---|" * len(panels),
    ]
    for task, method, name, means in rows:
        cells = [f"{means[p]:.3g}" if p in means else "—" for p in panels]
        table.append(f"| {task} | {method} | {name} | " + " | ".join(cells) + " |")
    return table


def _smooth(values: np.ndarray, window: int) -> np.ndarray:
    if window <= 1 or len(values) < window:
        return values
    kernel = np.ones(window) / window
    padded = np.concatenate([np.full(window - 1, values[0]), values])
    return np.convolve(padded, kernel, mode="valid")


def main(argv: list[str] | None = None) -> str:
    parser = argparse.ArgumentParser(
        prog="python -m torchrl_vlearn.diagnostics", description=__doc__.split("\n")[0]
    )
    parser.add_argument("runs", nargs="+", help="run directories (or folders of them)")
    parser.add_argument("--out", default="results/diagnostics.png", help="PNG path")
    parser.add_argument("--smooth", type=int, default=5, help="moving-average window")
    parser.add_argument(
        "--window",
        nargs=2,
        type=float,
        metavar=("START", "END"),
        help="also tabulate each run's mean of every panel over these frames",
    )
    args = parser.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    per_run = []  # (task, method, run name, diagnostics)
    for run_dir, cfg in find_runs(args.runs):
        diagnostics = read_diagnostics(run_dir)
        if diagnostics:
            per_run.append((cfg["env"]["name"], method_label(cfg), run_dir.name, diagnostics))
    if not per_run:
        raise FileNotFoundError(
            f"No run under {args.runs} logged Vlearn's diagnostics (scalars/train/ess.csv "
            "and friends): pass Vlearn run directories written with logger.backend=csv."
        )
    # before any drawing, so that a --window outside the runs fails at once
    window_table = _window_table(per_run, *args.window) if args.window else []
    groups = defaultdict(list)
    for task, method, _, diagnostics in per_run:
        groups[(task, method)].append(diagnostics)
    # a panel only some runs log (the entropy bound's) is left out when none of these did
    panels = [p for p in PANELS if any(p in r for runs in groups.values() for r in runs)]
    cols = 3
    rows = -(-len(panels) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 3.2 * rows), squeeze=False)
    table = [
        "| task | method | panel | start of learning | end |",
        "|---|---|---|---|---|",
    ]
    # one colour per (task, method) in every panel, also where a run lacks a panel
    colors = {key: f"C{i}" for i, key in enumerate(sorted(groups))}
    for ax, panel in zip(axes.flat, panels):
        for (task, method), runs in sorted(groups.items()):
            series = [r[panel] for r in runs if panel in r]
            if not series:
                continue
            end = min(s[0][-1] for s in series)
            grid = np.unique(np.concatenate([s[0] for s in series]))
            grid = grid[grid <= end]
            values = np.stack([np.interp(grid, f, v) for f, v in series])
            values = np.stack([_smooth(v, args.smooth) for v in values])
            label = f"{task} {method} (n={len(series)})"
            color = colors[(task, method)]
            ax.plot(grid, values.mean(0), label=label, color=color)
            ax.fill_between(grid, values.min(0), values.max(0), color=color, alpha=0.2)
            table.append(
                f"| {task} | {method} | {panel} | {values.mean(0)[0]:.3g} | "
                f"{values.mean(0)[-1]:.3g} |"
            )
        ax.set(title=panel, xlabel="frames")
        ax.xaxis.set_major_formatter(lambda x, _: f"{x / 1000:g}k")
    for ax in axes.flat[len(panels) :]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7)
    out = Path(args.out)
    command = save_figure(fig, out, "torchrl_vlearn.diagnostics", argv, width=120)
    if window_table:
        table += ["", *window_table]
    text = f"Made by `{command}`.\n\n" + "\n".join(table) + "\n"
    out.with_suffix(".md").write_text(text)
    print(text)
    print(f"Figure: {out}")
    return text


if __name__ == "__main__":
    main()
