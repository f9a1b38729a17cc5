"""Smoke tests of the benchmark scripts: they run end to end and write their tables.

Speed itself is never asserted here (SPEC: speed lives in benchmarks, not in timed tests).
"""

from __future__ import annotations

import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


def run_script(*args: str) -> None:
    subprocess.run(
        [sys.executable, *args], cwd=ROOT, check=True, capture_output=True, timeout=600
    )


def table_numbers(path: Path) -> list[float]:
    rows = [
        line
        for line in path.read_text().splitlines()
        if line.startswith("| ") and "---" not in line
    ]
    return [float(x) for row in rows[1:] for x in re.findall(r"\d+\.\d+", row)]


class TestBenchmarkScripts:
    def test_update_speed_writes_finite_table(self, tmp_path):
        out = tmp_path / "update_speed.md"
        run_script(
            "benchmarks/update_speed.py",
            "--sizes",
            "cheetah",
            "--repeats",
            "1",
            "--calls",
            "1",
            "--out",
            str(out),
        )
        numbers = table_numbers(out)
        assert numbers and all(math.isfinite(x) and x > 0 for x in numbers)

    def test_projection_speed_writes_finite_table(self, tmp_path):
        out = tmp_path / "projection_speed.md"
        run_script(
            "benchmarks/projection_speed.py",
            "--dims",
            "2",
            "--repeats",
            "1",
            "--calls",
            "1",
            "--out",
            str(out),
        )
        numbers = table_numbers(out)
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
        # A second call finds the run finished and does not run it again.
        out = subprocess.run(
            [sys.executable, *args],
            cwd=ROOT,
            check=True,
            capture_output=True,
            text=True,
        )
        assert "skip vlearn_cartpole-swingup_s0 (done)" in out.stdout


def test_diagnostics_plot_reads_the_logged_scalars(tmp_path):
    """The diagnostics grid from a tiny Vlearn run: every panel found, SNR = |mean|/std."""
    from recipes.vlearn import train as vlearn_train
    from tests.test_recipes import make_cfg
    from torchrl_vlearn import diagnostics

    summary = vlearn_train.main(make_cfg("vlearn", tmp_path))
    run_dir = Path(summary["run_dir"])
    found = diagnostics.read_diagnostics(run_dir)
    assert set(found) == set(diagnostics.PANELS)
    frames, snr = found["advantage SNR: abs(mean) / std"]
    _, mean = diagnostics._read(run_dir, "train/advantage_mean")
    _, std = diagnostics._read(run_dir, "train/advantage_std")
    np.testing.assert_allclose(snr, np.abs(mean) / std)
    out = tmp_path / "diag.png"
    text = diagnostics.main([str(run_dir), "--out", str(out)])
    assert out.stat().st_size > 0 and "ESS / batch" in text


def test_learning_driver_labels_ablations_and_shares_the_fast_network_with_sac(
    tmp_path,
):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import learning
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    import yaml

    fast = yaml.safe_load((ROOT / "recipes/vlearn/preset/fast.yaml").read_text())
    sac_overrides = dict(
        o.split("=", 1) for o in learning.ALGORITHMS["sac-fastnet"][1] if "=" in o
    )
    for key, value in fast["network"].items():
        assert yaml.safe_load(sac_overrides[f"network.{key}"]) == value, key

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
