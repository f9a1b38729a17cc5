r"""Final return against one config value: a one-factor sweep, from recipe run directories.

Usage::

    python -m torchrl_vlearn.plot_sweep runs/*_walker-walk_s* \
        --key loss.advantage_lambda --out results/walker_lambda.png

Runs (found as :mod:`torchrl_vlearn.plot` finds them) are grouped by task (``env.name``) and
by the value of ``--key``, a dotted path into each run's ``config.yaml``. Per group the figure
shows, against that value, the interquartile mean over seeds of the final return and of the
mean over evaluations (the area under the curve per frame), each with its 95%
stratified-bootstrap CI, and every seed's final return as a dot; the markdown table beside it
gives the same numbers and each seed's final. All runs of a task are cut at the frames every
one of them reached, so the values compare at equal frames.

A sweep changes one thing. Runs of a task whose configs differ anywhere else are refused, with
the keys that differ, unless those keys are named with ``--ignore`` (``seed``, ``algorithm``
— the run's name —, ``resume`` and ``logger`` never count). A key that some configs lack
(an option added after those runs were made) is not refused but listed under the table, so
that the reader can check that those runs ran the option's default.
"""

from __future__ import annotations

from collections import defaultdict
from numbers import Real

import numpy as np

from torchrl_vlearn.config_keys import flatten, under
from torchrl_vlearn.plot import (
    aligned_returns,
    bootstrap_ci,
    iqm,
    load_runs,
    run_arguments,
    save_figure_and_table,
)

__all__ = ["config_value", "differing_keys", "main", "sweep_groups"]

# What always differs between the runs of one sweep, or does not change what is learned.
ALWAYS_IGNORED = ("seed", "algorithm", "resume", "logger")


def config_value(cfg: dict, key: str):
    """The value at the dotted ``key`` of a nested config (``"loss.advantage_lambda"``)."""
    node = cfg
    for depth, part in enumerate(key.split(".")):
        if not isinstance(node, dict) or part not in node:
            where = ".".join(key.split(".")[:depth]) or "the config"
            options = sorted(node) if isinstance(node, dict) else []
            raise KeyError(
                f"--key {key}: {where} has no {part!r}; its keys are {options}. "
                "Pass a dotted path as the run's config.yaml spells it."
            )
        node = node[part]
    return node


def differing_keys(
    configs: list[dict], ignore: tuple[str, ...] = ()
) -> tuple[list[str], list[str]]:
    """``(differ, partial)``: the dotted keys that every config has but not with one value,
    and those that only some configs have; keys at or under ``ignore`` and
    ``ALWAYS_IGNORED`` are left out."""
    flat = [flatten(cfg) for cfg in configs]
    keys = set().union(*flat)
    skip = ALWAYS_IGNORED + tuple(ignore)
    differ, partial = [], []
    for key in sorted(k for k in keys if not under(k, skip)):
        if not all(key in f for f in flat):
            partial.append(key)
        elif len({repr(f[key]) for f in flat}) > 1:
            differ.append(key)
    return differ, partial


def sweep_groups(
    groups: dict[tuple[str, str], list[dict]], key: str, ignore: tuple[str, ...] = ()
) -> tuple[dict[str, dict[object, list[dict]]], dict[str, list[str]]]:
    """``({task: {value: runs}}, {task: partial keys})`` from :func:`load_runs`' groups,
    refusing a task whose runs differ in anything but ``key`` (and ``ignore``)."""
    by_task: dict[str, dict[object, list[dict]]] = defaultdict(lambda: defaultdict(list))
    for (task, _), runs in groups.items():
        for run in runs:
            try:
                value = config_value(run["config"], key)
            except KeyError as error:
                raise KeyError(f"{run['dir']}: {error.args[0]}") from None
            if isinstance(value, (dict, list)):
                raise ValueError(
                    f"--key {key} is a {type(value).__name__} in {run['dir']}; a sweep "
                    "needs one value per run: name a key below it."
                )
            by_task[task][value].append(run)
    partial = {}
    for task, values in by_task.items():
        runs = [run for group in values.values() for run in group]
        differ, partial[task] = differing_keys(
            [run["config"] for run in runs], (key, *ignore)
        )
        if differ:
            raise ValueError(
                f"{task}: the runs differ in {differ} as well as in {key}, so this is "
                "not a one-factor sweep. Leave out the runs that differ, or pass "
                + " ".join(f"--ignore {k}" for k in differ)
                + " if those keys do not change what is learned."
            )
    return {t: dict(v) for t, v in sorted(by_task.items())}, partial


def _numeric(values) -> bool:
    """Whether the swept values are numbers (an axis), not labels (categories)."""
    return all(isinstance(v, Real) and not isinstance(v, bool) for v in values)


def _ordered(values) -> list:
    return sorted(values) if _numeric(values) else sorted(values, key=repr)


def _summaries(values: dict[object, list[dict]], reps: int, seed: int) -> list[dict]:
    """Per value: frames, finals and means over evaluations, their IQMs and CIs."""
    order = _ordered(values)
    groups = [sorted(values[v], key=lambda r: r["seed"]) for v in order]
    grid, curves = aligned_returns([run for group in groups for run in group])
    rows, start = [], 0
    for value, group in zip(order, groups):
        scores = curves[start : start + len(group)]
        start += len(group)
        final, average = scores[:, -1], scores.mean(axis=1)
        rows.append(
            {
                "value": value,
                "frames": int(grid[-1]),
                "seeds": [r["seed"] for r in group],
                "final": final,
                "average": average,
                "final_iqm": float(iqm(final)),
                "final_ci": bootstrap_ci([final], reps=reps, seed=seed),
                "average_iqm": float(iqm(average)),
                "average_ci": bootstrap_ci([average], reps=reps, seed=seed),
            }
        )
    return rows


def _table(key: str, summaries: dict[str, list[dict]], partial) -> str:
    lines = [
        f"| task | {key} | seeds | frames | IQM final return [95% CI] | final return by "
        "seed | IQM mean over evaluations [95% CI] |",
        "|---|---|---|---|---|---|---|",
    ]
    for task, rows in summaries.items():
        for row in rows:
            by_seed = ", ".join(
                f"s{s} {v:.1f}" for s, v in zip(row["seeds"], row["final"])
            )
            lines.append(
                f"| {task} | {row['value']} | {len(row['seeds'])} | {row['frames']} | "
                f"{row['final_iqm']:.1f} [{row['final_ci'][0]:.1f}, "
                f"{row['final_ci'][1]:.1f}] | {by_seed} | {row['average_iqm']:.1f} "
                f"[{row['average_ci'][0]:.1f}, {row['average_ci'][1]:.1f}] |"
            )
    for task, keys in partial.items():
        if keys:
            lines.append(
                f"\n{task}: not in every run's config (check that the runs without them "
                f"ran their defaults): {', '.join(keys)}."
            )
    return "\n".join(lines)


def _draw(ax, task: str, key: str, rows: list[dict]) -> None:
    numeric = _numeric([r["value"] for r in rows])
    xs = np.array([r["value"] if numeric else i for i, r in enumerate(rows)], float)
    span = (xs.max() - xs.min()) or 1.0
    for name, label, marker, colour, dodge in (
        ("final", "final return", "o", "tab:blue", -0.012),
        ("average", "mean over evaluations", "s", "tab:orange", 0.012),
    ):
        centre = np.array([r[f"{name}_iqm"] for r in rows])
        ci = np.array([r[f"{name}_ci"] for r in rows], float).T
        at = xs + dodge * span
        ax.errorbar(
            at,
            centre,
            yerr=[centre - ci[0], ci[1] - centre],
            fmt=marker + ("-" if numeric else ""),
            color=colour,
            capsize=3,
            label=f"{label} (IQM, 95% CI)",
        )
        if name == "final":
            for x, row in zip(at, rows):
                ax.scatter(
                    np.full(len(row["final"]), x),
                    row["final"],
                    s=10,
                    color=colour,
                    alpha=0.45,
                    zorder=3,
                )
    # the swept values as ticks, each with its number of seeds
    ax.set_xticks(xs, [f"{r['value']}\nn={len(r['seeds'])}" for r in rows])
    ax.set(
        title=f"{task}, {rows[0]['frames'] / 1000:g}k frames (dots: each seed's final)",
        xlabel=key,
        ylabel="eval return",
    )
    ax.legend(fontsize="small")


def main(argv: list[str] | None = None) -> str:
    parser = run_arguments("torchrl_vlearn.plot_sweep", __doc__, "results/sweep.png")
    parser.add_argument(
        "--key", required=True, help="dotted config key the runs sweep, e.g. loss.tau"
    )
    parser.add_argument(
        "--ignore",
        action="append",
        default=[],
        metavar="KEY",
        help="a config key (or section) that may differ too (repeatable)",
    )
    args = parser.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = load_runs(args.runs, args.max_frames)
    by_task, partial = sweep_groups(groups, args.key, tuple(args.ignore))
    summaries = {
        task: _summaries(values, args.reps, args.seed)
        for task, values in by_task.items()
    }
    fig, axes = plt.subplots(
        1, len(summaries), figsize=(5.5 * len(summaries), 4.4), squeeze=False
    )
    for ax, (task, rows) in zip(axes.flat, summaries.items()):
        _draw(ax, task, args.key, rows)
    body = f"{_table(args.key, summaries, partial)}\n"
    return save_figure_and_table(fig, body, args, "torchrl_vlearn.plot_sweep", argv)


if __name__ == "__main__":
    main()
