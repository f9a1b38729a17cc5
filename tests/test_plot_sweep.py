"""``python -m torchrl_vlearn.plot_sweep``: final return against one config value."""

from __future__ import annotations

import pytest
import yaml


def write_run(
    root, name, *, seed, lam, task="walker-walk", extra=None, frames=(0, 1000, 2000)
):
    """A run whose return is frames / 100 + 100 λ + seed (final: 20 + 100 λ + seed)."""
    run = root / name
    run.mkdir()
    cfg = {
        "algorithm": name.rsplit("_", 1)[0],
        "seed": seed,
        "env": {"name": task, "action_repeat": 2},
        "loss": {"advantage_lambda": lam, "critic_lambda": 0.95},
        "logger": {"run_dir": str(run)},
        **(extra or {}),
    }
    (run / "config.yaml").write_text(yaml.safe_dump(cfg))
    returns = [f"{f},{f / 100 + 100 * lam + seed}" for f in frames]
    (run / "eval.csv").write_text("\n".join(["frames,return_mean", *returns]) + "\n")
    return run


def write_sweep(root, lambdas=(0.0, 0.5), seeds=(0, 1, 2), extra=None):
    for lam in lambdas:
        for seed in seeds:
            write_run(root, f"lam{lam}_s{seed}", seed=seed, lam=lam, extra=extra)


def sweep(root, *args, key="loss.advantage_lambda"):
    """The table of ``python -m torchrl_vlearn.plot_sweep root --key key *args``."""
    from torchrl_vlearn import plot_sweep

    out = root / "sweep.png"
    return plot_sweep.main([str(root), "--key", key, "--out", str(out), *args])


def test_sweep_writes_figure_and_a_row_per_value(tmp_path):
    write_sweep(tmp_path)
    table = sweep(tmp_path, "--reps", "100")
    out = tmp_path / "sweep.png"
    assert out.stat().st_size > 0 and out.with_suffix(".md").read_text() == table
    # finals 20 + 100 λ + seed: IQM (the mean, below 4 seeds) 21 at λ = 0, 71 at λ = 0.5;
    # the mean over evaluations (at 0, 1000, 2000 frames) is 10 less
    assert "| walker-walk | 0.0 | 3 | 2000 | 21.0 [" in table
    assert "| s0 70.0, s1 71.0, s2 72.0 | 61.0 [" in table
    assert table.index("| 0.0 |") < table.index("| 0.5 |")


def test_values_sort_numerically_not_as_text(tmp_path):
    write_sweep(tmp_path, lambdas=(0.25, 0.125, 1.0), seeds=(0,))
    rows = [
        line.split(" | ")[1]
        for line in sweep(tmp_path).splitlines()
        if "| walker-walk |" in line
    ]
    assert rows == ["0.125", "0.25", "1.0"]


def test_all_values_compare_at_the_frames_every_run_reached(tmp_path):
    write_run(tmp_path, "short_s0", seed=0, lam=0.0, frames=(0, 1000))
    write_run(tmp_path, "long_s0", seed=0, lam=0.5, frames=(0, 1000, 2000))
    # λ = 0.5 at 1000 frames: 10 + 50 + 0
    assert "| walker-walk | 0.5 | 1 | 1000 | 60.0 [" in sweep(tmp_path)


def test_runs_that_differ_in_another_key_are_refused_by_name(tmp_path):
    write_sweep(tmp_path, extra={"projection": {"entropy": 0.25}})
    write_run(
        tmp_path, "floor_s3", seed=3, lam=0.5, extra={"projection": {"entropy": 0.5}}
    )
    with pytest.raises(ValueError, match=r"differ in \['projection.entropy'\].*--ignore"):
        sweep(tmp_path)


def test_ignore_lets_a_named_key_differ(tmp_path):
    write_run(tmp_path, "a_s0", seed=0, lam=0.0, extra={"compile": {"enabled": False}})
    write_run(tmp_path, "b_s0", seed=0, lam=0.5, extra={"compile": {"enabled": True}})
    assert "| walker-walk | 0.5 | 1 |" in sweep(tmp_path, "--ignore", "compile")


def test_a_key_only_some_configs_have_is_listed_not_refused(tmp_path):
    write_run(tmp_path, "old_s0", seed=0, lam=0.0)
    write_run(tmp_path, "new_s0", seed=0, lam=0.5, extra={"optim": {"clip": 1.0}})
    table = sweep(tmp_path)
    assert "walker-walk: not in every run's config" in table and "optim.clip" in table


def test_a_key_a_run_lacks_names_the_run_and_the_keys_there(tmp_path):
    write_run(tmp_path, "a_s0", seed=0, lam=0.0)
    with pytest.raises(KeyError, match=r"a_s0.*loss has no 'lambda'.*advantage_lambda"):
        sweep(tmp_path, key="loss.lambda")


def test_a_section_is_not_a_value(tmp_path):
    write_run(tmp_path, "a_s0", seed=0, lam=0.0)
    with pytest.raises(ValueError, match="--key loss is a dict.*name a key below it"):
        sweep(tmp_path, key="loss")


def test_each_task_is_its_own_sweep(tmp_path):
    write_run(tmp_path, "w_s0", seed=0, lam=0.0)
    write_run(tmp_path, "c_s0", seed=0, lam=0.5, task="cheetah-run")
    table = sweep(tmp_path)
    assert "| cheetah-run | 0.5 | 1 |" in table and "| walker-walk | 0.0 | 1 |" in table


def test_non_numeric_values_are_categories(tmp_path):
    for kind in ("kl", "w2"):
        extra = {"projection": {"kind": kind}}
        write_run(tmp_path, f"{kind}_s0", seed=0, lam=0.0, extra=extra)
    table = sweep(tmp_path, key="projection.kind")
    assert "| walker-walk | kl | 1 |" in table and "| walker-walk | w2 | 1 |" in table
