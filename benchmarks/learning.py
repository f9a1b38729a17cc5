"""Learning benchmark: Vlearn, SAC and V-trace on the public task set, resumable.

Runs the recipes one after another (or ``--jobs`` at a time) for a fixed frame budget and
several seeds, each into ``<results>/<algo>_<task>_s<seed>/``. A finished run (its
``DONE`` marker exists) is skipped; an interrupted one resumes exactly from its checkpoint
(which keeps the replay buffer's filled rows) with the same overrides: a resume whose
run-defining options differ from the checkpoint's config is refused, naming them (a preset
changed since, an override left off). Then
the plot command aggregates the results directory (IQM curves with 95% bootstrap bands and
a markdown table)::

    nohup python benchmarks/learning.py --results results/learning > learning.log 2>&1 &
    python -m torchrl_vlearn.plot results/learning/* --out docs/figures/learning

``--archive docs/data/learning_runs`` also copies each finished run's config, evaluations
and scalars to ``docs/data/learning_runs/<results directory name>/<run>/`` (a few hundred
kB, without checkpoints or videos), where they can be committed: a results directory is not
in the repository and has been lost with the machine before. While a run goes, its archive
is refreshed every ``--archive-every`` seconds and marked ``PARTIAL`` (so is a failed run's),
so that the curve so far can be committed too; the plot warns about such runs.

Defaults are the issue's set: cheetah-run, humanoid-stand, dog-stand at action repeat 2,
200k frames, 3 seeds of Vlearn and SAC, V-trace on dog-stand. Any further arguments after
``--`` are hydra overrides passed to every run (e.g. ``-- projection.mean_bound=0.1``).

``vlearn-fast`` is Vlearn's ``preset=fast``; ``sac-fastnet`` is SAC with that preset's
network section. An ablation gets its own name with ``--label``::

    python benchmarks/learning.py --algos vlearn --vtrace-tasks --label vlearn-ln \\
        --tasks dog-stand -- network.layer_norm=true
"""

from __future__ import annotations

import argparse
import itertools
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from torchrl_vlearn.plot import PARTIAL_MARKER as PARTIAL

FAST_PRESET = Path(__file__).resolve().parents[1] / "recipes/vlearn/preset/fast.yaml"


# Keys of preset=fast's network section that choose Vlearn's policy distribution, not the
# network: SAC keeps its own (its entropy temperature sets its std), so that SAC with fast's
# network stays the network comparison its runs since 2026-12-17 were made as.
POLICY_CHOICES = ("state_dependent_std",)


def fast_network_overrides() -> list[str]:
    """The ``network`` section of Vlearn's ``preset=fast``, less its
    :data:`POLICY_CHOICES`, as hydra overrides, so that SAC can be run with the same
    network improvements (a fair comparison)."""
    from omegaconf import OmegaConf

    network = OmegaConf.load(FAST_PRESET).network
    return [
        f"network.{k}={list(v) if OmegaConf.is_list(v) else v}".replace(" ", "")
        for k, v in network.items()
        if k not in POLICY_CHOICES
    ]


# algorithm label -> (recipe module, extra overrides)
ALGORITHMS = {
    "vlearn": ("recipes.vlearn.train", []),
    "vlearn-fast": ("recipes.vlearn.train", ["preset=fast", "algorithm=vlearn-fast"]),
    "vtrace": ("recipes.vlearn.train", ["loss.critic_loss=vtrace", "algorithm=vtrace"]),
    "sac": ("recipes.sac.train", []),
    "sac-fastnet": (
        "recipes.sac.train",
        [*fast_network_overrides(), "algorithm=sac-fastnet"],
    ),
}
DEFAULT_TASKS = ["cheetah-run", "humanoid-stand", "dog-stand"]


def run_command(
    algo: str, task: str, seed: int, run_dir: Path, args, overrides: list[str]
) -> list[str]:
    module, extra = ALGORITHMS[algo]
    if args.label:  # an ablation: its own name in run directories and plots
        extra = [*extra, f"algorithm={args.label}"]
    cmd = [
        sys.executable,
        "-m",
        module,
        f"env.name={task}",
        f"env.action_repeat={args.action_repeat}",
        f"seed={seed}",
        f"collector.total_frames={args.frames}",
        f"logger.run_dir={run_dir}",
        f"checkpoint.every_frames={args.checkpoint_every}",
        # An interrupted run resumes exactly, not from an empty buffer (the checkpoint
        # keeps the filled rows only: ~115 MB for dog-stand at 100k frames).
        "checkpoint.replay_buffer=true",
        # SPEC §4: 10k warm-up transitions, whatever the action repeat.
        f"collector.init_random_frames={args.warmup_transitions * args.action_repeat}",
        *extra,
        *overrides,
    ]
    checkpoint = run_dir / "checkpoints" / "last.pt"
    if checkpoint.exists():
        cmd.append(f"resume={checkpoint}")
    return cmd


def run_one(job, args, overrides) -> str:
    algo, task, seed = job
    run_dir = args.results / f"{args.label or algo}_{task}_s{seed}"
    if (run_dir / "DONE").exists():
        archived = archived_path(run_dir, args.archive) if args.archive else None
        if archived and (not archived.exists() or (archived / PARTIAL).exists()):
            # finished before --archive was given, or after its last partial copy
            archive_run(run_dir, args.archive)
        return f"skip {run_dir.name} (done)"
    run_dir.mkdir(parents=True, exist_ok=True)
    cmd = run_command(algo, task, seed, run_dir, args, overrides)
    start = time.time()
    with open(run_dir / "stdout.log", "a") as log:
        log.write(f"$ {' '.join(cmd)}\n")
        log.flush()
        process = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
        while True:
            try:
                code = process.wait(timeout=args.archive_every)
                break
            except subprocess.TimeoutExpired:
                # A run longer than the session that started it has been lost with its
                # machine, results directory and all: keep its curve so far committable.
                archive_unfinished(run_dir, args)
    if code == 0:
        (run_dir / "DONE").write_text(f"{time.time() - start:.0f} s\n")
        if args.archive:
            archive_run(run_dir, args.archive)
        return f"done {run_dir.name} in {time.time() - start:.0f} s"
    archive_unfinished(run_dir, args)
    return f"FAILED {run_dir.name} (exit {code}; see {run_dir / 'stdout.log'})"


def archived_path(run_dir: Path, archive: Path) -> Path:
    """``archive/<results directory name>/<run name>``: the results directory is part of
    the name because run names repeat across budgets (``results/learning`` at 100k frames
    and ``results/learning200k`` both hold a ``vlearn-fast_dog-stand_s0``)."""
    return archive / run_dir.parent.name / run_dir.name


def archive_unfinished(run_dir: Path, args) -> None:
    """:func:`archive_run` marked partial, once the run has evaluated at least once."""
    if args.archive and (run_dir / "eval.csv").exists():
        archive_run(run_dir, args.archive, partial=True)


def archive_run(run_dir: Path, archive: Path, partial: bool = False) -> Path:
    """Copy what the plot and diagnostics commands read (``config.yaml``, ``eval.csv``,
    ``scalars/``) and what the run was made with (``versions.yaml``, absent in runs made
    before it was written; a resumed part's ``config_resume.yaml`` and
    ``versions_resume.yaml``) to :func:`archived_path`: a few hundred kB that can be
    committed, where the run directory itself (checkpoints with the replay buffer,
    videos) cannot. ``partial``: the run has not finished; a ``PARTIAL`` file says so
    (the plot warns about such runs), and the finished run's archive replaces it."""
    target = archived_path(run_dir, archive)
    if target.exists():
        shutil.rmtree(target)
    target.mkdir(parents=True)
    for name in ("config.yaml", "eval.csv"):
        shutil.copy2(run_dir / name, target / name)
    for name in ("versions.yaml", "config_resume.yaml", "versions_resume.yaml"):
        if (run_dir / name).exists():
            shutil.copy2(run_dir / name, target / name)
    if (run_dir / "scalars").exists():  # a partial run may not have logged yet
        shutil.copytree(run_dir / "scalars", target / "scalars")
    if partial:
        (target / PARTIAL).write_text(
            "unfinished: copied while the run was going (or after it failed); "
            f"see {run_dir / 'stdout.log'}\n"
        )
    return target


def main():
    argv = sys.argv[1:]
    overrides = argv[argv.index("--") + 1 :] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--results", type=Path, default=Path("results/learning"))
    parser.add_argument("--tasks", nargs="+", default=DEFAULT_TASKS)
    parser.add_argument(
        "--algos", nargs="+", default=["vlearn", "sac"], choices=list(ALGORITHMS)
    )
    parser.add_argument(
        "--vtrace-tasks",
        nargs="*",
        default=["dog-stand"],
        help="tasks that also get V-trace",
    )
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument(
        "--label",
        default=None,
        help="name the runs (directory prefix and plot group) for an ablation; "
        "use with one --algos entry and the overrides after --",
    )
    parser.add_argument("--frames", type=int, default=200_000)
    parser.add_argument("--action-repeat", type=int, default=2)
    parser.add_argument("--checkpoint-every", type=int, default=20_000)
    parser.add_argument("--warmup-transitions", type=int, default=10_000)
    parser.add_argument(
        "--archive",
        type=Path,
        default=None,
        help="copy each finished run's config, evaluations and scalars (no checkpoints, "
        "no videos) into this directory, e.g. docs/data/learning_runs, to commit them",
    )
    parser.add_argument(
        "--archive-every",
        type=float,
        default=600.0,
        help="seconds between copies of a running run's results so far into --archive "
        "(marked PARTIAL), so that a curve outlives a machine lost mid-run",
    )
    parser.add_argument(
        "--jobs", type=int, default=1, help="runs at a time (each uses num_threads)"
    )
    args = parser.parse_args(argv)
    if args.label and (len(args.algos) > 1 or args.vtrace_tasks):
        parser.error(
            "--label names one algorithm's runs: give one --algos entry and "
            "--vtrace-tasks with no tasks"
        )
    jobs = list(itertools.product(args.algos, args.tasks, args.seeds))
    jobs += [
        ("vtrace", task, seed)
        for task in args.vtrace_tasks
        for seed in args.seeds
        if "vtrace" not in args.algos
    ]
    print(f"{len(jobs)} runs into {args.results}", flush=True)
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        for message in pool.map(lambda job: run_one(job, args, overrides), jobs):
            print(message, flush=True)


if __name__ == "__main__":
    main()
