r"""Learning curves and final-return tables from recipe run directories.

Usage::

    python -m torchrl_vlearn.plot runs/vlearn_* runs/sac_* --out results/curves.png

Each run directory (written by ``recipes/*/train.py``) holds ``config.yaml`` and
``eval.csv``; a directory without ``eval.csv`` is searched for run directories below it.
Runs are grouped by task (``env.name``) and method (``algorithm``, plus the critic variant
for Vlearn: ``vlearn-vtrace``, ``vlearn-none``). Per group and evaluation point the figure
shows the interquartile mean (IQM) over seeds with a 95% stratified-bootstrap confidence
band, as rliable does (Agarwal et al., 2021); the markdown table gives the final returns and
each run's mean over its evaluations (the area under its curve per frame, less noisy than one
final evaluation: the measure to compare single-seed sweep points by) and the training time
to the last frame. ``--max-frames`` cuts every run at one frame budget, so longer runs compare
with shorter ones at equal frames; ``--x-axis time`` plots the returns against training
wall-clock minutes instead of frames (returns per hour, not per frame). ``--compare A B`` (repeatable)
adds rliable's probability of improvement P(A > B) per task and over the tasks both ran,
and how many of the seeds both ran end with A's final above B's.
``--published`` draws the published SAC numbers of :mod:`torchrl_vlearn.published` at equal
frames on the tasks whose runs use their action repeat, 2.

Training time is what the csv logger's ``scalars/time/`` records for the phases that make up
training (collecting, writing and sampling the replay buffer, the updates), summed; evaluation
and checkpoints are left out, since how often they run is a harness choice. A resumed run's
clock restarts with its process; the segments are stitched at the resume point. Times are
only comparable between runs made on the same machine with the same concurrency.

.. math::
    \mathrm{IQM}(x_{1..n}) = \frac{1}{n - 2\lfloor n/4 \rfloor}
        \sum_{i=\lfloor n/4 \rfloor + 1}^{n - \lfloor n/4 \rfloor} x_{(i)}

(the 25%-trimmed mean of the sorted scores :math:`x_{(i)}`; below 4 seeds it is the mean).

Examples:
    >>> import numpy as np
    >>> float(iqm(np.array([0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 100.0])))
    3.5
    >>> low, high = bootstrap_ci([np.array([1.0, 2.0, 3.0, 4.0])], reps=200, seed=0)
    >>> bool(1.0 <= low <= high <= 4.0)
    True
"""

from __future__ import annotations

import argparse
import csv
import itertools
import shlex
import sys
import textwrap
import warnings
from collections import defaultdict
from pathlib import Path

import numpy as np
import yaml

from torchrl_vlearn.published import SOURCE as PUBLISHED_SOURCE, published_points

# The file that marks a run directory copied before its run finished
# (``benchmarks/learning.py --archive``): such a run is read, with a warning.
PARTIAL_MARKER = "PARTIAL"

__all__ = [
    "aligned_returns",
    "bootstrap_ci",
    "draw_published",
    "find_runs",
    "iqm",
    "load_runs",
    "main",
    "method_label",
    "probability_of_improvement",
    "run_arguments",
    "same_seed_wins",
    "save_figure_and_table",
    "train_minutes",
]

# The recipes' ``time/`` phases that are training (``recipes/common/loop.py``);
# ``eval`` and ``checkpoint`` are not.
TRAIN_PHASES = ("collect", "extend", "sample", "critic_update", "update")


def iqm(scores: np.ndarray, axis: int = 0) -> np.ndarray:
    """Interquartile mean along ``axis``: the mean of the middle 50% of the scores."""
    scores = np.sort(np.asarray(scores, dtype=float), axis=axis)
    n = scores.shape[axis]
    cut = n // 4
    return np.take(scores, np.arange(cut, n - cut), axis=axis).mean(axis=axis)


def bootstrap_ci(
    strata: list[np.ndarray],
    *,
    statistic=iqm,
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Percentile CI of ``statistic`` with runs resampled within each stratum (task).

    Args:
        strata: one array per task of shape ``[runs, *points]``; runs are resampled with
            replacement inside their own task, and the statistic is taken over all
            resampled runs together.

    Keyword Args:
        statistic: reduces axis 1 of ``[reps, runs, *points]``. Defaults to :func:`iqm`.
        reps: bootstrap replications. Defaults to ``2000``.
        confidence: CI level. Defaults to ``0.95``.
        seed: RNG seed. Defaults to ``0``.

    Returns:
        ``(low, high)`` with the shape of ``points``.
    """
    rng = np.random.default_rng(seed)
    resampled = []
    for scores in strata:
        scores = np.asarray(scores, dtype=float)
        idx = rng.integers(0, len(scores), size=(reps, len(scores)))
        resampled.append(scores[idx])
    stats = statistic(np.concatenate(resampled, axis=1), axis=1)
    alpha = (1 - confidence) / 2
    return np.quantile(stats, alpha, axis=0), np.quantile(stats, 1 - alpha, axis=0)


def _label(cfg: dict) -> str:
    variant = cfg.get("loss", {}).get("critic_loss", "wis")
    if cfg["algorithm"] == "vlearn" and variant != "wis":
        return f"vlearn-{variant}"
    return cfg["algorithm"]


def find_runs(paths: list[str]) -> list[tuple[Path, dict]]:
    """``(run_dir, config)`` of every run directory (one with ``eval.csv``) in ``paths``."""
    run_dirs = []
    for path in map(Path, paths):
        if not path.exists():
            raise FileNotFoundError(
                f"{str(path)!r} does not exist (a shell glob that matches nothing is "
                "passed on as it is): pass existing run directories or folders."
            )
        if (path / "eval.csv").exists():
            run_dirs.append(path)
        else:
            # a run directory holds config.yaml next to eval.csv (the csv logger's
            # scalars/time/eval.csv, the time spent evaluating, is not one)
            run_dirs.extend(
                sorted(
                    p.parent
                    for p in path.rglob("eval.csv")
                    if (p.parent / "config.yaml").exists()
                )
            )
    if not run_dirs:
        raise FileNotFoundError(
            f"No eval.csv under {paths}: pass recipe run directories."
        )
    return [
        (run_dir, yaml.safe_load((run_dir / "config.yaml").read_text()))
        for run_dir in run_dirs
    ]


def method_label(cfg: dict) -> str:
    """The method a run belongs to: ``algorithm``, plus Vlearn's critic variant."""
    return _label(cfg)


def _cumulative_seconds(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``(frames, seconds)`` of one ``scalars/time/<phase>.csv``, resumed segments stitched.

    A resumed process logs again from the batch after its checkpoint, with its clock at
    zero: the earlier rows from there on (work the interruption lost) are dropped, and the
    new values are offset by the time at the last row kept, the checkpoint's.
    """
    points: dict[int, float] = {}
    offset, last_frame, last_value = 0.0, -1, 0.0
    with open(path) as f:
        for frame_text, value_text in csv.reader(f):
            frame, value = int(float(frame_text)), float(value_text)
            if frame <= last_frame or value < last_value:
                points = {p: v for p, v in points.items() if p < frame}
                offset = points[max(points)] if points else 0.0
            points[frame] = offset + value
            last_frame, last_value = frame, value
    frames = np.array(sorted(points))
    return frames, np.array([points[p] for p in frames])


def train_minutes(run_dir: str | Path, frames: np.ndarray) -> np.ndarray | None:
    """Training wall-clock minutes of a run at each of ``frames`` (``TRAIN_PHASES`` summed
    from its csv logger's ``scalars/time/``); ``None`` for a run without those files."""
    time_dir = Path(run_dir) / "scalars" / "time"
    paths = [time_dir / f"{phase}.csv" for phase in TRAIN_PHASES]
    paths = [path for path in paths if path.exists()]
    if not paths:
        return None
    total = np.zeros(len(frames))
    for path in paths:
        logged, seconds = _cumulative_seconds(path)
        # a phase that has not started yet (sampling before the warm-up ends) took 0 s
        total += np.interp(frames, logged, seconds, left=0.0)
    return total / 60.0


def load_runs(
    paths: list[str], max_frames: int | None = None
) -> dict[tuple[str, str], list[dict]]:
    """``{(task, method): [{"frames", "returns", "minutes", "seed", "config", ...}, ...]}``,
    the evaluations up to ``max_frames`` (all when ``None``); ``minutes`` is
    :func:`train_minutes` at those frames (``None`` when the run logged no times) and
    ``config`` the run's ``config.yaml``."""
    groups = defaultdict(list)
    for run_dir, cfg in find_runs(paths):
        with open(run_dir / "eval.csv") as f:
            rows = list(csv.DictReader(f))
        # A resumed run may repeat evaluations after its checkpoint: keep the last one.
        by_frame = {int(r["frames"]): float(r["return_mean"]) for r in rows}
        frames = np.array(
            sorted(f for f in by_frame if max_frames is None or f <= max_frames)
        )
        if not len(frames):
            raise ValueError(
                f"{run_dir}: no evaluation at or below --max-frames={max_frames} "
                f"(its first is at {min(by_frame)} frames); raise --max-frames."
            )
        if (run_dir / PARTIAL_MARKER).exists():
            warnings.warn(
                f"{run_dir} is an unfinished run (archived while it was going, see its "
                f"PARTIAL file): its evaluations stop at {frames[-1]} frames, and the "
                "others of its group are cut there.",
                stacklevel=2,
            )
        groups[(cfg["env"]["name"], _label(cfg))].append(
            {
                "frames": frames,
                "returns": np.array([by_frame[f] for f in frames]),
                "minutes": train_minutes(run_dir, frames),
                "seed": cfg["seed"],
                "action_repeat": cfg["env"]["action_repeat"],
                "dir": str(run_dir),
                "config": cfg,
            }
        )
    return dict(groups)


def aligned_returns(
    runs: list[dict], x: str = "frames"
) -> tuple[np.ndarray, np.ndarray]:
    """``(grid, returns)``: every run of :func:`load_runs` interpolated on the evaluation
    points (``x``: ``"frames"`` or ``"minutes"``) up to the shortest run's end."""
    end = min(r[x][-1] for r in runs)
    grid = np.unique(np.concatenate([r[x] for r in runs]))
    grid = grid[grid <= end]
    return grid, np.stack([np.interp(grid, r[x], r["returns"]) for r in runs])


def _median_minutes(runs: list[dict]) -> str:
    if any(r["minutes"] is None for r in runs):
        return "—"
    return f"{np.median([r['minutes'][-1] for r in runs]):.0f}"


def _table(groups, reps: int, seed: int) -> str:
    lines = [
        "| task | method | frames | seeds | IQM final return [95% CI] | mean ± std "
        "| IQM mean over evaluations [95% CI] | training minutes (median) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for (task, method), runs in sorted(groups.items()):
        grid, scores = aligned_returns(runs)
        final, average = scores[:, -1], scores.mean(axis=1)
        low, high = bootstrap_ci([final], reps=reps, seed=seed)
        avg_low, avg_high = bootstrap_ci([average], reps=reps, seed=seed)
        lines.append(
            f"| {task} | {method} | {int(grid[-1])} | {len(runs)} | "
            f"{iqm(final):.1f} [{low:.1f}, {high:.1f}] | "
            f"{final.mean():.1f} ± {final.std():.1f} | "
            f"{iqm(average):.1f} [{avg_low:.1f}, {avg_high:.1f}] | "
            f"{_median_minutes(runs)} |"
        )
    return "\n".join(lines)


def probability_of_improvement(
    x: list[np.ndarray], y: list[np.ndarray], *, reps: int = 2000, seed: int = 0
) -> tuple[float, float, float]:
    r"""P(X > Y): how likely a run of method X beats a run of method Y on a random task of
    the list, with a 95% stratified-bootstrap CI, as rliable defines it.

    .. math::
        P(X > Y) = \frac{1}{T} \sum_t \frac{1}{n_t m_t} \sum_{i, j}
            \big([x_{t,i} > y_{t,j}] + \tfrac12 [x_{t,i} = y_{t,j}]\big)

    Args:
        x, y: one array of run scores per task (the same tasks, in the same order).

    Returns:
        ``(estimate, low, high)``.
    """
    if len(x) != len(y) or not x:
        raise ValueError(
            f"need the same tasks for both methods, got {len(x)} and {len(y)}"
        )

    def statistic(xs, ys):
        per_task = [
            (
                (a[..., :, None] > b[..., None, :])
                + 0.5 * (a[..., :, None] == b[..., None, :])
            ).mean(axis=(-1, -2))
            for a, b in zip(xs, ys)
        ]
        return np.mean(per_task, axis=0)

    rng = np.random.default_rng(seed)

    def resample(scores):
        scores = np.asarray(scores, dtype=float)
        return scores[rng.integers(0, len(scores), size=(reps, len(scores)))]

    stats = statistic([resample(a) for a in x], [resample(b) for b in y])
    low, high = np.quantile(stats, [0.025, 0.975])
    estimate = statistic(
        [np.asarray(a, float) for a in x], [np.asarray(b, float) for b in y]
    )
    return float(estimate), float(low), float(high)


def same_seed_wins(
    ours: list[dict], theirs: list[dict], ours_final, theirs_final
) -> tuple[int, int]:
    """``(wins, pairs)``: of the seeds that each side ran exactly once, how many ended with
    ``ours`` strictly above ``theirs`` (a seed run twice on one side, e.g. recorded and
    rerun, has no single partner and is left out)."""

    def by_seed(runs, finals):
        seeds = [r["seed"] for r in runs]
        return {s: f for s, f in zip(seeds, finals) if seeds.count(s) == 1}

    a, b = by_seed(ours, ours_final), by_seed(theirs, theirs_final)
    shared = sorted(set(a) & set(b))
    return sum(bool(a[s] > b[s]) for s in shared), len(shared)


def _comparison(groups, method: str, baseline: str, reps: int, seed: int) -> str:
    """Markdown: P(method > baseline) per task and over the tasks both ran, each task's
    runs cut at the frames all of them reached, and how many same-seed finals are
    better."""
    tasks = sorted(t for t, m in groups if m == method and (t, baseline) in groups)
    if not tasks:
        methods = sorted({m for _, m in groups})
        raise ValueError(
            f"--compare {method} {baseline}: no task has runs of both; the methods here "
            f"are {methods}."
        )
    lines = [
        f"P({method} > {baseline}): the chance that a run of the first beats a run of "
        "the second (0.5: no difference), 95% stratified-bootstrap CI.",
        "",
        "| task | runs | frames | by final return | by mean over evaluations "
        "| same-seed finals better |",
        "|---|---|---|---|---|---|",
    ]
    scores = {"final": ([], []), "average": ([], [])}
    total_wins = total_pairs = 0
    for task in tasks:
        ours, theirs = groups[(task, method)], groups[(task, baseline)]
        grid, curves = aligned_returns(ours + theirs)
        row, finals = [], curves[:, -1]
        for kind, per_run in (("final", finals), ("average", curves.mean(1))):
            a, b = per_run[: len(ours)], per_run[len(ours) :]
            scores[kind][0].append(a)
            scores[kind][1].append(b)
            est, low, high = probability_of_improvement([a], [b], reps=reps, seed=seed)
            row.append(f"{est:.2f} [{low:.2f}, {high:.2f}]")
        wins, pairs = same_seed_wins(
            ours, theirs, finals[: len(ours)], finals[len(ours) :]
        )
        total_wins, total_pairs = total_wins + wins, total_pairs + pairs
        lines.append(
            f"| {task} | {len(ours)} vs {len(theirs)} | {int(grid[-1])} | "
            f"{row[0]} | {row[1]} | {wins} of {pairs} |"
        )
    overall = [
        "{:.2f} [{:.2f}, {:.2f}]".format(
            *probability_of_improvement(*scores[kind], reps=reps, seed=seed)
        )
        for kind in ("final", "average")
    ]
    lines.append(
        f"| all {len(tasks)} tasks | | | {overall[0]} | {overall[1]} "
        f"| {total_wins} of {total_pairs} |"
    )
    return "\n".join(lines)


_TITLE_LINES = 4


def save_figure(
    fig, out: Path, module: str, argv: list[str] | None, *, width: int, dpi: int = 120
) -> str:
    """Title ``fig`` with the command that made it, save it to ``out``; return the command."""
    import matplotlib.pyplot as plt

    command = f"python -m {module} " + " ".join(
        shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:])
    )
    # Wrapped: a command naming several run directories is wider than the figure. A
    # shell glob can expand to dozens of them; the title keeps the first lines (the
    # table beside the figure has the whole command).
    lines = textwrap.wrap(command, width)
    if len(lines) > _TITLE_LINES:
        lines = lines[: _TITLE_LINES - 1] + ["… (whole command in the table beside)"]
    fig.suptitle("\n".join(lines), fontsize=7)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return command


_PUBLISHED_STYLE = {
    "SAC": ("o", "black"),
    "SAC+SimBa": ("s", "dimgray"),
    "TD7": ("^", "gray"),
}


def draw_published(ax, task: str, max_frames: int) -> list[str]:
    """Published mean ± std (:mod:`torchrl_vlearn.published`) on ``ax`` up to
    ``max_frames``, side by side at each frame count; returns the algorithms drawn."""
    points = published_points(task, max_frames)
    for i, (algorithm, curve) in enumerate(points.items()):
        frames, means, stds = zip(*curve)
        # Dodged by 1.5% of the axis, so that the bars at one frame count stay apart.
        dodge = (i - (len(points) - 1) / 2) * 0.015 * max_frames
        frames = [f + dodge for f in frames]
        marker, colour = _PUBLISHED_STYLE.get(algorithm, ("d", "gray"))
        has_std = all(s is not None for s in stds)
        ax.errorbar(
            frames,
            means,
            yerr=stds if has_std else None,
            fmt=marker,
            color=colour,
            markersize=5,
            capsize=3,
            label=f"published {algorithm}" + ("" if has_std else " (mean)"),
        )
    return list(points)


def run_arguments(module: str, doc: str, out: str) -> argparse.ArgumentParser:
    """The command line this module and :mod:`torchrl_vlearn.plot_sweep` share: the run
    directories, the figure and table paths, the bootstrap and the frame budget."""
    parser = argparse.ArgumentParser(
        prog=f"python -m {module}", description=doc.split("\n")[0]
    )
    parser.add_argument(
        "runs", nargs="+", help="run directories (or folders holding them)"
    )
    parser.add_argument("--out", default=out, help="PNG path")
    parser.add_argument(
        "--table", default=None, help="markdown path; defaults to --out with .md"
    )
    parser.add_argument("--reps", type=int, default=2000, help="bootstrap replications")
    parser.add_argument("--seed", type=int, default=0, help="bootstrap RNG seed")
    parser.add_argument(
        "--max-frames",
        type=int,
        default=None,
        help="use only the evaluations up to this many frames (compare at equal frames)",
    )
    return parser


def main(argv: list[str] | None = None) -> str:
    parser = run_arguments("torchrl_vlearn.plot", __doc__, "results/curves.png")
    parser.add_argument(
        "--x-axis",
        choices=("frames", "time"),
        default="frames",
        help="returns against frames, or against training wall-clock minutes",
    )
    parser.add_argument(
        "--compare",
        nargs=2,
        action="append",
        metavar=("METHOD", "BASELINE"),
        default=[],
        help="add P(METHOD > BASELINE) per task and over the tasks to the table "
        "(repeatable)",
    )
    parser.add_argument(
        "--published",
        action="store_true",
        help="draw the published SAC (SAC+SimBa, TD7) mean ± std at equal frames on each "
        "task whose runs all use action repeat 2 (frames axis only)",
    )
    args = parser.parse_args(argv)
    if args.published and args.x_axis == "time":
        raise ValueError(
            "--published needs the frames axis (--x-axis frames): the published runs "
            "have no training minutes."
        )

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = load_runs(args.runs, args.max_frames)
    comparisons = [
        _comparison(groups, *pair, args.reps, args.seed) for pair in args.compare
    ]
    x = "minutes" if args.x_axis == "time" else "frames"
    if x == "minutes":
        untimed = [
            r["dir"] for rs in groups.values() for r in rs if r["minutes"] is None
        ]
        if untimed:
            raise ValueError(
                f"--x-axis time needs each run's scalars/time/ (the csv logger's); "
                f"{untimed} have none. Plot them by frames (the default)."
            )
    tasks = sorted({task for task, _ in groups})
    # One colour per method on every panel; two panels a row beyond two tasks.
    methods = sorted({method for _, method in groups})
    palette = plt.cm.tab10.colors if len(methods) <= 10 else plt.cm.tab20.colors
    colours = dict(zip(methods, itertools.cycle(palette)))
    ncols = min(len(tasks), 2)
    nrows = -(-len(tasks) // ncols)
    fig, axes = plt.subplots(
        nrows, ncols, figsize=(5.5 * ncols, 3.8 * nrows + 0.6), squeeze=False
    )
    for ax in axes.flat[len(tasks) :]:
        ax.set_visible(False)
    drew_published = False
    for ax, task in zip(axes.flat, tasks):
        for (t, method), runs in sorted(groups.items()):
            if t != task:
                continue
            grid, scores = aligned_returns(runs, x)
            low, high = bootstrap_ci([scores], reps=args.reps, seed=args.seed)
            colour = colours[method]
            ax.plot(grid, iqm(scores), color=colour, label=f"{method} (n={len(runs)})")
            ax.fill_between(grid, low, high, color=colour, alpha=0.2)
        task_runs = [r for (t, _), rs in groups.items() if t == task for r in rs]
        if args.published and all(r["action_repeat"] == 2 for r in task_runs):
            drawn = draw_published(ax, task, max(r["frames"][-1] for r in task_runs))
            drew_published = drew_published or bool(drawn)
        ax.set(
            title=task,
            xlabel=(
                "frames (simulator steps)"
                if x == "frames"
                else "training wall-clock (minutes, without evaluation)"
            ),
            ylabel="eval return (IQM, 95% CI)",
        )
        if x == "frames":
            ax.xaxis.set_major_formatter(lambda v, _: f"{v / 1000:g}k")
        ax.legend(fontsize="small" if len(methods) > 6 else None)
    body = f"{_table(groups, args.reps, args.seed)}\n"
    if drew_published:
        body += f"\nPublished points (mean ± std over seeds): {PUBLISHED_SOURCE}.\n"
    for comparison in comparisons:
        body += f"\n{comparison}\n"
    return save_figure_and_table(fig, body, args, "torchrl_vlearn.plot", argv)


def save_figure_and_table(
    fig, body: str, args: argparse.Namespace, module: str, argv: list[str] | None
) -> str:
    """Save ``fig`` to ``args.out`` and the markdown ``body``, headed by the command that
    made both, to ``args.table`` (``--out`` with ``.md`` when unset); print and return it."""
    out = Path(args.out)
    command = save_figure(fig, out, module, argv, width=85)
    table = f"Made by `{command}`.\n\n{body}"
    table_path = Path(args.table) if args.table else out.with_suffix(".md")
    table_path.write_text(table)
    print(table)
    print(f"Figure: {out}\nTable: {table_path}")
    return table


if __name__ == "__main__":
    main()
