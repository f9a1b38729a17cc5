"""Smoke tests of the benchmark scripts: they run end to end and write their tables.

Speed itself is never asserted here (SPEC: speed lives in benchmarks, not in timed tests).
"""

from __future__ import annotations

import importlib
import math
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from torchrl_vlearn import plot

ROOT = Path(__file__).resolve().parents[1]


def run_script(*args: str) -> None:
    subprocess.run(
        [sys.executable, *args], cwd=ROOT, check=True, capture_output=True, timeout=600
    )


def usage_error(*args: str) -> str:
    """The message of a script that refuses its arguments (argparse's exit status 2)."""
    result = subprocess.run(
        [sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 2, result.stderr
    return result.stderr


def import_benchmark(name: str):
    """A script of ``benchmarks/`` as a module (the folder is not a package)."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        return importlib.import_module(name)
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))


def table_numbers(path: Path) -> list[float]:
    rows = [
        line
        for line in path.read_text().splitlines()
        if line.startswith("| ") and "---" not in line
    ]
    return [float(x) for row in rows[1:] for x in re.findall(r"\d+\.\d+", row)]


def speed_table_numbers(tmp_path: Path, script: str, *args: str) -> list[float]:
    """Run a speed script once at one repeat of one call; the numbers of its table."""
    out = tmp_path / f"{script}.md"
    run_script(
        f"benchmarks/{script}.py", *args, "--repeats", "1", "--calls", "1", "--out", str(out)
    )
    return table_numbers(out)


class TestBenchmarkScripts:
    def test_update_speed_writes_finite_table(self, tmp_path):
        numbers = speed_table_numbers(tmp_path, "update_speed", "--sizes", "cheetah")
        assert numbers and all(math.isfinite(x) and x > 0 for x in numbers)

    def test_update_speed_refuses_cuda_graphs_on_cpu(self):
        error = usage_error("benchmarks/update_speed.py", "--cudagraphs")
        assert "--cudagraphs records CUDA graphs and needs --device cuda" in error

    @pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
    def test_update_speed_names_missing_cuda_device(self):
        error = usage_error("benchmarks/update_speed.py", "--device", "cuda")
        assert "--device cuda: torch.cuda.is_available() is False" in error

    def test_critic_step_speed_writes_finite_table(self, tmp_path):
        numbers = speed_table_numbers(tmp_path, "critic_step_speed")
        assert len(numbers) == 2 * 7  # two cases, seven numbers each
        assert all(math.isfinite(x) and x > 0 for x in numbers)

    def test_projection_speed_writes_finite_table(self, tmp_path):
        numbers = speed_table_numbers(tmp_path, "projection_speed", "--dims", "2")
        assert len(numbers) >= 7 and all(math.isfinite(x) and x > 0 for x in numbers)

    @pytest.mark.slow
    def test_learning_driver_runs_then_skips_finished_runs(self, tmp_path):
        args = [
            "benchmarks/learning.py",
            "--results",
            str(tmp_path),
            "--tasks",
            "cartpole-swingup",
            "--algos",
            "vlearn",
            "--vtrace-tasks",
            "--seeds",
            "0",
            "--frames",
            "600",
            "--warmup-transitions",
            "100",
            "--archive",
            str(tmp_path / "archive"),
            "--",
            "collector.frames_per_batch=200",
            "network.hidden_sizes=[16,16]",
            "eval.every_frames=600",
            "eval.episodes=1",
            "optim.batch_size=32",
        ]
        run_script(*args)
        run_dir = tmp_path / "vlearn_cartpole-swingup_s0"
        assert (run_dir / "DONE").exists()
        rows = (run_dir / "eval.csv").read_text().splitlines()
        assert rows[-1].startswith("600,")
        # Its checkpoint keeps the replay buffer, so an interrupted run resumes exactly.
        state = torch.load(run_dir / "checkpoints" / "last.pt", weights_only=False)
        rows = state["replay_buffer"]["_storage"]["filled_rows"]
        assert rows.shape == (600 // 2,)  # every transition, at action repeat 2
        # The archived copy holds what the plot reads, and nothing heavy.
        archived = tmp_path / "archive" / tmp_path.name / run_dir.name
        assert (archived / "eval.csv").read_text() == (run_dir / "eval.csv").read_text()
        assert (archived / "scalars" / "train" / "ess.csv").exists()
        assert not (archived / "checkpoints").exists()
        [[run]] = plot.load_runs([str(archived)]).values()
        assert run["dir"] == str(archived) and run["returns"].size == 1
        # A second call finds the run finished and does not run it again; it archives a
        # finished run that is not archived yet.
        shutil.rmtree(archived)
        out = subprocess.run(
            [sys.executable, *args],
            cwd=ROOT,
            check=True,
            capture_output=True,
            text=True,
        )
        assert "skip vlearn_cartpole-swingup_s0 (done)" in out.stdout
        assert (archived / "eval.csv").read_text() == (run_dir / "eval.csv").read_text()


def test_diagnostics_plot_reads_the_logged_scalars(tmp_path):
    """The diagnostics grid from a tiny Vlearn run: every panel found, SNR = |mean|/std."""
    from recipes.vlearn import train as vlearn_train
    from tests.test_recipes import make_cfg
    from torchrl_vlearn import diagnostics

    # with entropy control, so that its panel is logged too
    summary = vlearn_train.main(
        make_cfg("vlearn", tmp_path, "projection.entropy.enabled=true")
    )
    run_dir = Path(summary["run_dir"])
    found = diagnostics.read_diagnostics(run_dir)
    # the adapted pessimism's panels need a finished policy episode, which 800 frames of
    # cartpole do not hold (test_recipes.py, TestAdaptivePessimism, reads them)
    adaptive = {"value error on training episodes", "ensemble pessimism beta"}
    assert set(found) == set(diagnostics.PANELS) - adaptive
    frames, snr = found["advantage SNR: abs(mean) / std"]
    _, mean = diagnostics._read(run_dir, "train/advantage_mean")
    _, std = diagnostics._read(run_dir, "train/advantage_std")
    np.testing.assert_allclose(snr, np.abs(mean) / std)
    out = tmp_path / "diag.png"
    text = diagnostics.main([str(run_dir), "--out", str(out), "--window", "0", "1e9"])
    assert out.stat().st_size > 0 and "ESS / batch" in text
    # the per-run table names the run and gives the mean over the whole window
    [row] = [
        line
        for line in text.splitlines()
        if line.startswith("|") and line.split("|")[3].strip() == run_dir.name
    ]
    _, ess = found["ESS / batch"]
    assert f"| {ess.mean():.3g} |" in row
    # a window past the run's training fails before any figure is written
    late = tmp_path / "late.png"
    with pytest.raises(ValueError, match="pick a --window"):
        diagnostics.main([str(run_dir), "--out", str(late), "--window", "1e12", "2e12"])
    assert not late.exists()


def test_diagnostics_window_means_average_only_the_steps_inside_it():
    from torchrl_vlearn import diagnostics

    frames = np.array([10, 20, 30, 40])
    found = {
        "ESS / batch": (frames, np.array([1.0, 2.0, 4.0, 8.0])),
        "policy entropy": (np.array([10]), np.array([5.0])),
    }
    means = diagnostics.window_means(found, 20, 30)
    # both ends are inside; a panel with no step inside is left out, not NaN
    assert means == {"ESS / batch": 3.0}
    with pytest.raises(ValueError, match="START < END"):
        diagnostics.window_means(found, 30, 20)


def test_learning_driver_labels_ablations_and_shares_the_fast_network_with_sac(
    tmp_path,
):
    learning = import_benchmark("learning")
    import yaml

    fast = yaml.safe_load((ROOT / "recipes/vlearn/preset/fast.yaml").read_text())
    sac_overrides = dict(
        o.split("=", 1) for o in learning.ALGORITHMS["sac-fastnet"][1] if "=" in o
    )
    for key, value in fast["network"].items():
        if key in learning.POLICY_CHOICES:  # Vlearn's policy, not the shared network
            assert f"network.{key}" not in sac_overrides, key
        else:
            assert yaml.safe_load(sac_overrides[f"network.{key}"]) == value, key
    assert "network.architecture" in sac_overrides

    args = learning.argparse.Namespace(
        label="vlearn-ln",
        action_repeat=2,
        frames=1000,
        checkpoint_every=500,
        warmup_transitions=10,
        results=tmp_path,
    )
    cmd = learning.run_command(
        "vlearn", "dog-stand", 3, tmp_path / "x", args, ["network.layer_norm=true"]
    )
    assert cmd[-2:] == ["algorithm=vlearn-ln", "network.layer_norm=true"]


@pytest.mark.parametrize("true_scale", [30.0, 500.0, 5000.0])
def test_gradient_noise_scale_recovers_a_known_noise_scale(true_scale):
    """Batch gradients G + N(0, Σ/B) with tr(Σ)/|G|² known: the estimate finds it."""
    gradient_noise = import_benchmark("gradient_noise")
    rng = np.random.default_rng(0)
    dim, count, small, big = 200, 4000, 64, 2048
    signal = rng.normal(size=dim)
    sigma = np.sqrt(true_scale * (signal**2).sum() / dim)  # tr(Σ) = dim σ²

    def squared_norms(batch):
        grads = signal + rng.normal(scale=sigma / np.sqrt(batch), size=(count, dim))
        return (grads**2).sum(-1)

    estimate = gradient_noise.noise_scale(
        squared_norms(small), squared_norms(big), small, big
    )
    assert estimate == pytest.approx(true_scale, rel=0.1)


def test_gradient_noise_scale_is_infinite_when_the_norm_falls_as_pure_noise():
    gradient_noise = import_benchmark("gradient_noise")
    small = np.full(8, 4.0)
    # |g|² falls as 1/B from 16 to 256 transitions: no signal under the noise
    assert gradient_noise.noise_scale(small, small * 16 / 256, 16, 256) == np.inf


def test_gradient_noise_scale_is_zero_when_the_norm_does_not_fall():
    gradient_noise = import_benchmark("gradient_noise")
    small = np.full(8, 4.0)
    assert gradient_noise.noise_scale(small, small * 1.0001, 16, 256) == 0.0


@pytest.mark.parametrize("recipe", ["vlearn", "sac"])
def test_gradient_noise_reads_a_recipe_checkpoint(tmp_path, recipe):
    """From a tiny run's checkpoint: a row per optimised network, finite numbers."""
    from recipes.sac import train as sac_train
    from recipes.vlearn import train as vlearn_train
    from tests.test_recipes import make_cfg

    gradient_noise = import_benchmark("gradient_noise")
    main = {"vlearn": vlearn_train.main, "sac": sac_train.main}[recipe]
    summary = main(make_cfg(recipe, tmp_path, "checkpoint.replay_buffer=true"))
    out = tmp_path / "noise.md"
    gradient_noise.main(
        [summary["run_dir"], "--small", "8", "--big", "32", "--count", "4"]
        + ["--out", str(out)]
    )
    rows = [r for r in out.read_text().splitlines() if r.startswith("| ")][1:]
    assert sorted(r.split(" | ")[2] for r in rows) == ["actor", "critic"]
    for row in rows:
        cosine = float(row.split(" | ")[3].split(" ± ")[0])
        assert -1.0 <= cosine <= 1.0


def test_gradient_noise_refuses_a_checkpoint_without_its_replay_buffer(tmp_path):
    from recipes.vlearn import train as vlearn_train
    from tests.test_recipes import make_cfg

    gradient_noise = import_benchmark("gradient_noise")
    summary = vlearn_train.main(
        make_cfg("vlearn", tmp_path, "checkpoint.replay_buffer=false")
    )
    with pytest.raises(ValueError, match="checkpoint.replay_buffer=true"):
        gradient_noise.main([summary["run_dir"], "--count", "4"])


def test_gradient_noise_adam_preconditioner_is_one_over_root_v_hat_plus_eps():
    """Checked against Adam's second moment written out by hand, after three steps."""
    from recipes.common import OptimizerGroup

    gradient_noise = import_benchmark("gradient_noise")
    torch.manual_seed(0)
    param = torch.nn.Parameter(torch.randn(5, 3))
    adam = torch.optim.Adam([param], lr=1e-3, betas=(0.9, 0.99), eps=1e-6)
    grads = [torch.randn(5, 3) for _ in range(3)]
    for g in grads:
        param.grad = g.clone()
        adam.step()
    v = sum(
        (1 - 0.99) * 0.99 ** (len(grads) - 1 - i) * g**2 for i, g in enumerate(grads)
    )
    v_hat = v / (1 - 0.99 ** len(grads))
    expected = (1 / (v_hat.sqrt() + 1e-6)).reshape(-1).double()
    group = OptimizerGroup("actor", ("loss_actor",), [param], adam)
    torch.testing.assert_close(gradient_noise.adam_preconditioner(group), expected)


def test_gradient_noise_adam_preconditioner_refuses_an_unstepped_optimiser():
    from recipes.common import OptimizerGroup

    gradient_noise = import_benchmark("gradient_noise")
    param = torch.nn.Parameter(torch.zeros(2))
    group = OptimizerGroup("critic", (), [param], torch.optim.Adam([param]))
    with pytest.raises(ValueError, match="no Adam state"):
        gradient_noise.adam_preconditioner(group)


def test_archived_runs_of_two_results_directories_do_not_overwrite_each_other(tmp_path):
    """The same run name at two frame budgets (``results/learning`` and
    ``results/learning200k``) is archived twice, not once over the other."""
    learning = import_benchmark("learning")
    archive = tmp_path / "archive"
    for budget in ("learning", "learning200k"):
        run_dir = tmp_path / budget / "vlearn-fast_dog-stand_s0"
        (run_dir / "scalars" / "train").mkdir(parents=True)
        (run_dir / "config.yaml").write_text("seed: 0\n")
        (run_dir / "eval.csv").write_text(f"frames\n{budget}\n")
        (run_dir / "scalars" / "train" / "ess.csv").write_text("step,value\n")
        (run_dir / "checkpoints").mkdir()
        learning.archive_run(run_dir, archive)
    for budget in ("learning", "learning200k"):
        archived = archive / budget / "vlearn-fast_dog-stand_s0"
        assert (archived / "eval.csv").read_text() == f"frames\n{budget}\n"
        assert not (archived / "checkpoints").exists()


def test_archive_keeps_the_runs_versions_when_it_has_them(tmp_path):
    """``versions.yaml`` (and a resumed part's ``config_resume.yaml`` and
    ``versions_resume.yaml``) travel with the run; runs made before it was written still
    archive."""
    learning = import_benchmark("learning")
    resumed = ("versions.yaml", "config_resume.yaml", "versions_resume.yaml")
    for name, files in (("new_s0", resumed), ("old_s0", ())):
        run_dir = tmp_path / "results" / name
        (run_dir / "scalars").mkdir(parents=True)
        for kept in ("config.yaml", "eval.csv", *files):
            (run_dir / kept).write_text(kept)
        archived = learning.archive_run(run_dir, tmp_path / "archive")
        for optional in resumed:
            assert (archived / optional).exists() == (optional in files)


def test_the_documented_run_archive_is_not_git_ignored():
    """``--archive docs/data/learning_runs`` exists so that runs can be committed; a
    ``.gitignore`` pattern such as ``runs/`` would silently keep them out."""
    if not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    learning = import_benchmark("learning")
    archive = re.search(r"--archive (\S+)``", learning.__doc__).group(1)
    probe = f"{archive}/learning/vlearn_dog-stand_s0/scalars/train/ess.csv"
    ignored = subprocess.run(
        ["git", "check-ignore", "-q", probe], cwd=ROOT, capture_output=True
    )
    assert ignored.returncode == 1, f"{probe} is git-ignored: {ignored.stdout!r}"


def _fake_run_command(script: str):
    """A ``run_command`` stand-in that runs ``script`` (python) in the run directory."""

    def run_command(algo, task, seed, run_dir, args, overrides):
        return [sys.executable, "-c", script, str(run_dir)]

    return run_command


def test_a_running_run_is_archived_as_partial_and_its_failure_keeps_the_curve(
    tmp_path, monkeypatch
):
    """A run longer than its session is lost with the machine: while it goes, and after
    it fails, its curve so far is copied to the archive, marked ``PARTIAL``."""
    learning = import_benchmark("learning")
    script = textwrap.dedent(
        """
        import sys, time
        from pathlib import Path
        run_dir = Path(sys.argv[1])
        (run_dir / "config.yaml").write_text(
            "seed: 0\\nalgorithm: vlearn\\nenv: {name: dog-stand, action_repeat: 2}\\n"
        )
        (run_dir / "eval.csv").write_text("frames,return_mean\\n1000,1.0\\n")
        time.sleep(1.5)  # long enough for a partial copy at --archive-every 0.2
        copy = run_dir.parents[1] / "archive" / run_dir.parent.name / run_dir.name
        (run_dir / "seen").write_text(str((copy / "PARTIAL").exists()))
        (run_dir / "eval.csv").write_text("frames,return_mean\\n1000,1.0\\n2000,2.0\\n")
        sys.exit(3)
        """
    )
    monkeypatch.setattr(learning, "run_command", _fake_run_command(script))
    args = learning.argparse.Namespace(
        results=tmp_path / "results",
        label=None,
        archive=tmp_path / "archive",
        archive_every=0.2,
    )
    message = learning.run_one(("vlearn", "dog-stand", 0), args, [])
    assert message.startswith("FAILED vlearn_dog-stand_s0 (exit 3")
    seen = tmp_path / "results" / "vlearn_dog-stand_s0" / "seen"
    assert seen.read_text() == "True"  # the copy made while it ran
    archived = tmp_path / "archive" / "results" / "vlearn_dog-stand_s0"
    assert (archived / learning.PARTIAL).exists()
    assert archived.joinpath("eval.csv").read_text().endswith("2000,2.0\n")
    with pytest.warns(UserWarning, match="unfinished run.*stop at 2000 frames"):
        plot.load_runs([str(archived)])


def test_a_finished_run_replaces_its_partial_archive(tmp_path, monkeypatch):
    """The copy made while a run went is replaced, ``PARTIAL`` and all, once it
    finishes, also when it finished in an earlier call (skipped as done)."""
    learning = import_benchmark("learning")
    run_dir = tmp_path / "results" / "vlearn_dog-stand_s0"
    (run_dir / "scalars").mkdir(parents=True)
    (run_dir / "config.yaml").write_text("seed: 0\n")
    (run_dir / "eval.csv").write_text("frames,return_mean\n1000,1.0\n")
    archive = tmp_path / "archive"
    learning.archive_run(run_dir, archive, partial=True)
    (run_dir / "DONE").write_text("1 s\n")
    args = learning.argparse.Namespace(
        results=tmp_path / "results", label=None, archive=archive, archive_every=0.2
    )
    assert learning.run_one(("vlearn", "dog-stand", 0), args, []).startswith("skip")
    assert not (archive / "results" / run_dir.name / learning.PARTIAL).exists()
    script = "import sys; sys.exit(0)"  # a run that finishes at once
    monkeypatch.setattr(learning, "run_command", _fake_run_command(script))
    (run_dir / "DONE").unlink()
    learning.archive_run(run_dir, archive, partial=True)
    assert learning.run_one(("vlearn", "dog-stand", 0), args, []).startswith("done")
    assert not (archive / "results" / run_dir.name / learning.PARTIAL).exists()


@pytest.mark.parametrize("recipe", ["vlearn", "sac"])
def test_policy_entropy_of_a_checkpoint_obeys_the_squash(tmp_path, recipe):
    """The tanh contracts, so the squashed entropy is below the Gaussian's, and no density
    on cartpole's [-1, 1] has more entropy than the uniform's log 2."""
    from recipes.sac import train as sac_train
    from recipes.vlearn import train as vlearn_train
    from tests.test_recipes import make_cfg

    policy_entropy = import_benchmark("policy_entropy")
    main = {"vlearn": vlearn_train.main, "sac": sac_train.main}[recipe]
    summary = main(make_cfg(recipe, tmp_path, "network.state_dependent_std=false"))
    out = policy_entropy.policy_entropy(summary["run_dir"], steps=20, samples=256)
    # one learned std, one action dimension: the Gaussian's entropy is exact
    assert out["std_min"] == out["std_max"]
    gaussian = 0.5 * math.log(2 * math.pi * math.e) + math.log(out["std_median"])
    assert out["gaussian"] == pytest.approx(gaussian, abs=1e-5)
    assert out["squashed"] < out["gaussian"]
    assert out["squashed"] < math.log(2.0) + 0.05  # 5120 draws: Monte-Carlo error ~0.01


def test_policy_entropy_names_a_directory_without_a_checkpoint(tmp_path):
    policy_entropy = import_benchmark("policy_entropy")
    with pytest.raises(FileNotFoundError, match="checkpoints/last.pt"):
        policy_entropy.policy_entropy(tmp_path)
