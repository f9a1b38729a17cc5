"""``python -m torchrl_vlearn.plot``: run directories to IQM curves, tables, comparisons."""

from __future__ import annotations

from hypothesis import given, settings, strategies as st
import numpy as np
import pytest
import yaml


class TestPlot:
    @staticmethod
    def write_runs(
        tmp_path, task="cartpole-swingup", action_repeat=4, frames=(0, 1000, 2000)
    ):
        """4 seeds of Vlearn and of V-trace; return = frames / 100 + offset + seed."""
        for algorithm, variant, offset in [
            ("vlearn", "wis", 0.0),
            ("vlearn", "vtrace", -50.0),
        ]:
            for seed in range(4):
                run = tmp_path / f"{algorithm}-{variant}-{seed}"
                run.mkdir()
                cfg = {
                    "algorithm": algorithm,
                    "seed": seed,
                    "env": {"name": task, "action_repeat": action_repeat},
                    "loss": {"critic_loss": variant},
                }
                (run / "config.yaml").write_text(yaml.safe_dump(cfg))
                rows = ["frames,return_mean"] + [
                    f"{f},{f / 100 + offset + seed}" for f in frames
                ]
                (run / "eval.csv").write_text("\n".join(rows) + "\n")
                # the csv logger's time spent evaluating: not a run directory
                (run / "scalars" / "time").mkdir(parents=True)
                (run / "scalars" / "time" / "eval.csv").write_text("1000,0.5\n")

    def test_plot_writes_png_and_markdown_table(self, tmp_path):
        from torchrl_vlearn import plot

        self.write_runs(tmp_path)
        out = tmp_path / "fig" / "curves.png"
        table = plot.main([str(tmp_path), "--out", str(out), "--reps", "100"])
        assert out.stat().st_size > 0 and out.with_suffix(".md").exists()
        # final: IQM of 20 + seed over seeds 0..3; mean over evaluations: of 10 + seed
        assert "| cartpole-swingup | vlearn | 2000 | 4 | 21.5 [" in table
        assert "| 11.5 [" in table.split("| vlearn | ")[1].splitlines()[0]
        assert "| cartpole-swingup | vlearn-vtrace | 2000 | 4 |" in table

    def test_a_long_command_is_cut_in_the_title_and_whole_in_the_table(self, tmp_path):
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from torchrl_vlearn import plot

        argv = [f"results/learning/run_with_a_long_name_{i}" for i in range(40)]
        fig = plt.figure()
        command = plot.save_figure(
            fig, tmp_path / "f.png", "torchrl_vlearn.plot", argv, width=85
        )
        title = fig.get_suptitle().splitlines()
        assert len(title) == 4 and title[-1].startswith("…")
        assert command.endswith(argv[-1])

    def test_max_frames_compares_runs_at_equal_frames(self, tmp_path):
        from torchrl_vlearn import plot

        self.write_runs(tmp_path)
        out = tmp_path / "curves.png"
        table = plot.main(
            [str(tmp_path), "--out", str(out), "--reps", "100", "--max-frames", "1000"]
        )
        row = table.split("| vlearn | ")[1].splitlines()[0]
        assert row.startswith("1000 | 4 | 11.5 [") and "| 6.5 [" in row

    @staticmethod
    def write_times(run, phase, rows):
        (run / "scalars" / "time" / f"{phase}.csv").write_text(
            "".join(f"{frame},{seconds}\n" for frame, seconds in rows)
        )

    def test_training_minutes_sum_the_training_phases_but_not_evaluation(
        self, tmp_path
    ):
        from torchrl_vlearn import plot

        self.write_runs(tmp_path)
        run = tmp_path / "vlearn-wis-0"
        self.write_times(run, "collect", [(1000, 60.0), (2000, 120.0)])
        # sampling starts after the warm-up: no time before its first row
        self.write_times(run, "update", [(2000, 180.0)])
        minutes = plot.train_minutes(run, np.array([0, 1000, 2000]))
        np.testing.assert_allclose(
            minutes, [0.0, 1.0, 5.0]
        )  # eval.csv's 0.5 s left out

    def test_a_resumed_runs_clock_is_stitched_at_its_resume_point(self, tmp_path):
        from torchrl_vlearn import plot

        self.write_runs(tmp_path)
        run = tmp_path / "vlearn-wis-0"
        # first process: 60 s per 1000 frames up to 3000; killed, resumed from the
        # checkpoint at 2000 with a fresh clock, then 30 s per 1000 frames
        self.write_times(
            run,
            "collect",
            [(1000, 60), (2000, 120), (3000, 180), (3000, 30), (4000, 60)],
        )
        minutes = plot.train_minutes(run, np.array([2000, 3000, 4000]))
        np.testing.assert_allclose(minutes, [2.0, 2.5, 3.0])

    def test_a_run_without_time_scalars_has_no_training_minutes(self, tmp_path):
        from torchrl_vlearn import plot

        self.write_runs(tmp_path)
        assert plot.train_minutes(tmp_path / "vlearn-wis-0", np.array([0])) is None
        table = plot.main([str(tmp_path), "--out", str(tmp_path / "c.png")])
        assert table.split("| vlearn | ")[1].splitlines()[0].endswith("| — |")

    def test_time_axis_plots_returns_against_training_minutes(self, tmp_path):
        from torchrl_vlearn import plot

        self.write_runs(tmp_path)
        for run in tmp_path.iterdir():
            self.write_times(run, "collect", [(0, 0.0), (1000, 60.0), (2000, 90.0)])
        out = tmp_path / "time.png"
        table = plot.main([str(tmp_path), "--out", str(out), "--x-axis", "time"])
        assert out.stat().st_size > 0
        assert table.split("| vlearn | ")[1].splitlines()[0].endswith("| 2 |")

    def test_time_axis_names_the_runs_without_times(self, tmp_path):
        from torchrl_vlearn import plot

        self.write_runs(tmp_path)
        with pytest.raises(ValueError, match="vlearn-wis-0.*Plot them by frames"):
            plot.main(
                [str(tmp_path), "--out", str(tmp_path / "c.png"), "--x-axis", "time"]
            )

    def test_published_points_are_drawn_up_to_the_runs_last_frame(self, tmp_path):
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from torchrl_vlearn import plot

        _, ax = plt.subplots()
        assert plot.draw_published(ax, "humanoid-stand", 250_000) == [
            "SAC",
            "SAC+SimBa",
        ]
        sac = ax.containers[0]  # one errorbar container per algorithm, in that order
        # at the published frames, dodged sideways by less than 1% of the axis
        np.testing.assert_allclose(
            np.asarray(sac.lines[0].get_xdata(), float),
            [100_000, 200_000],
            atol=0.01 * 250_000,
        )
        assert list(sac.lines[0].get_ydata()) == [6, 14]
        assert plot.draw_published(ax, "cartpole-balance", 250_000) == []

        self.write_runs(tmp_path, "humanoid-stand", 2, (0, 100_000, 200_000))
        out = tmp_path / "c.png"
        table = plot.main([str(tmp_path), "--out", str(out), "--published"])
        assert "Published points (mean ± std over seeds): SonyResearch/simba" in table

    def test_published_points_need_the_runs_at_action_repeat_2(self, tmp_path):
        from torchrl_vlearn import plot

        self.write_runs(tmp_path)  # cartpole-swingup, which is published, at repeat 4
        table = plot.main(
            [str(tmp_path), "--out", str(tmp_path / "c.png"), "--published"]
        )
        assert "Published points" not in table

    def test_published_on_the_time_axis_is_refused_before_reading_runs(self, tmp_path):
        from torchrl_vlearn import plot

        missing = tmp_path / "no-such-run"
        with pytest.raises(ValueError, match="--published needs the frames axis"):
            plot.main([str(missing), "--published", "--x-axis", "time"])

    def test_published_points_need_the_frames_axis(self, tmp_path):
        from torchrl_vlearn import plot

        self.write_runs(tmp_path)
        with pytest.raises(ValueError, match="--published needs the frames axis"):
            plot.main(
                [
                    str(tmp_path),
                    "--out",
                    str(tmp_path / "c.png"),
                    "--x-axis",
                    "time",
                    "--published",
                ]
            )

    def test_a_path_that_does_not_exist_is_an_error(self, tmp_path):
        from torchrl_vlearn import plot

        with pytest.raises(FileNotFoundError, match="does not exist.*shell glob"):
            plot.main([str(tmp_path / "sac_*"), "--out", str(tmp_path / "c.png")])

    @settings(max_examples=50, deadline=None)
    @given(
        x=st.lists(
            st.lists(st.integers(0, 5), min_size=1, max_size=5), min_size=1, max_size=3
        ),
        y_seed=st.integers(0, 2**31 - 1),
    )
    def test_probability_of_improvement_is_complementary(self, x, y_seed):
        from torchrl_vlearn import plot

        rng = np.random.default_rng(y_seed)
        xs = [np.array(task, float) for task in x]
        ys = [rng.integers(0, 6, size=rng.integers(1, 6)).astype(float) for _ in x]
        forward = plot.probability_of_improvement(xs, ys, reps=20)[0]
        backward = plot.probability_of_improvement(ys, xs, reps=20)[0]
        assert forward + backward == pytest.approx(1.0)
        assert plot.probability_of_improvement(xs, xs, reps=20)[0] == pytest.approx(0.5)

    def test_compare_adds_the_probability_of_improvement(self, tmp_path):
        from torchrl_vlearn import plot

        self.write_runs(tmp_path)  # every Vlearn run is 50 above every V-trace run
        table = plot.main(
            [str(tmp_path), "--out", str(tmp_path / "c.png"), "--reps", "100"]
            + ["--compare", "vlearn", "vlearn-vtrace"]
        )
        assert "| cartpole-swingup | 4 vs 4 | 2000 | 1.00 [1.00, 1.00] |" in table
        assert "| all 1 tasks | | | 1.00 [1.00, 1.00] |" in table

    def test_compare_counts_the_same_seed_finals_that_are_better(self, tmp_path):
        from torchrl_vlearn import plot

        self.write_runs(tmp_path)  # seed s of Vlearn ends 50 above seed s of V-trace
        table = plot.main(
            [str(tmp_path), "--out", str(tmp_path / "c.png"), "--reps", "100"]
            + ["--compare", "vlearn", "vlearn-vtrace"]
            + ["--compare", "vlearn-vtrace", "vlearn"]
        )
        first, second = table.split("P(vlearn-vtrace > vlearn)")
        assert first.rstrip().endswith("| 4 of 4 |")
        assert "| 0 of 4 |" in second and "| 4 of 4 |" not in second

    def test_same_seed_wins_pairs_by_seed_and_leaves_out_a_seed_run_twice(self):
        from torchrl_vlearn.plot import same_seed_wins

        ours = [{"seed": 2}, {"seed": 0}, {"seed": 1}, {"seed": 1}]
        theirs = [{"seed": 0}, {"seed": 1}, {"seed": 2}, {"seed": 3}]
        # seed 0: 5 > 4; seed 2: 1 < 3; seed 1 is run twice on our side; 3 only theirs
        ours_final, theirs_final = [1.0, 5.0, 9.0, 9.0], [4.0, 0.0, 3.0, 0.0]
        assert same_seed_wins(ours, theirs, ours_final, theirs_final) == (1, 2)
        # a tie is not a win
        assert same_seed_wins([{"seed": 0}], [{"seed": 0}], [2.0], [2.0]) == (0, 1)

    def test_compare_is_repeatable(self, tmp_path):
        from torchrl_vlearn import plot

        self.write_runs(tmp_path)
        table = plot.main(
            [str(tmp_path), "--out", str(tmp_path / "c.png"), "--reps", "100"]
            + ["--compare", "vlearn", "vlearn-vtrace"]
            + ["--compare", "vlearn-vtrace", "vlearn"]
        )
        assert "P(vlearn > vlearn-vtrace)" in table
        assert "| cartpole-swingup | 4 vs 4 | 2000 | 0.00 [0.00, 0.00] |" in table

    def test_compare_names_the_methods_there_are(self, tmp_path):
        from torchrl_vlearn import plot

        self.write_runs(tmp_path)
        with pytest.raises(ValueError, match=r"--compare vlearn sac.*'vlearn-vtrace'"):
            plot.main(
                [str(tmp_path), "--out", str(tmp_path / "c.png")]
                + ["--compare", "vlearn", "sac"]
            )

    def test_max_frames_below_every_evaluation_is_an_error(self, tmp_path):
        from torchrl_vlearn import plot

        self.write_runs(tmp_path)
        with pytest.raises(ValueError, match="--max-frames=-1"):
            plot.main(
                [str(tmp_path), "--out", str(tmp_path / "c.png"), "--max-frames", "-1"]
            )
