"""Tests of the training recipes and their shared harness (``recipes/``).

Runs are tiny (dm_control cartpole, 32-unit nets, a few hundred frames) but always reach
gradient updates: warm-up frames < total frames, as TorchRL's sota checks set them. Most
runs go in-process through hydra's compose API; one goes through the real CLI.
"""

from __future__ import annotations

import csv
import math
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl_vlearn import diagnostics
from torchrl_vlearn.data import uniform_log_prob
from torchrl_vlearn.modules import ResidualBlock
from torchrl_vlearn.objectives import VLearnLoss
import yaml
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from recipes import common
from recipes.common import loop, networks, provenance
from recipes.common import CheckpointError
from recipes.common.episodes import EpisodeRecorder
from recipes.sac import train as sac_train
from recipes.vlearn import train as vlearn_train

ROOT = Path(__file__).resolve().parents[1]
RECIPES = {"vlearn": vlearn_train, "sac": sac_train}

# 4 frames per policy step keeps DMC episodes at 250 steps; 200-frame batches; 400 warm-up
# frames (100 uniform transitions), so updates start with the second batch.
TINY = [
    "env.name=cartpole-swingup",
    "env.action_repeat=4",
    "collector.total_frames=800",
    "collector.frames_per_batch=200",
    "collector.init_random_frames=400",
    "optim.batch_size=32",
    "network.hidden_sizes=[32,32]",
    "eval.every_frames=400",
    "eval.episodes=1",
    "checkpoint.every_frames=400",
]


def make_cfg(recipe: str, tmp_path: Path, *overrides: str):
    with initialize_config_dir(str(ROOT / "recipes" / recipe), version_base="1.3"):
        return compose(
            "config",
            overrides=[*TINY, f"logger.run_dir={tmp_path / recipe}", *overrides],
        )


def make_vlearn_loss(tmp_path, *overrides, action_dim=3):
    """The vlearn recipe's loss module and target updater for a 4-D observation."""
    from torchrl.data import Bounded

    cfg = make_cfg("vlearn", tmp_path, *overrides)
    spec = Bounded(-1.0, 1.0, shape=(action_dim,))
    agent = vlearn_train.make_agent(cfg, 4, spec)
    return agent.loss_module, agent.target_updater


def read_scalar(run_dir: Path, name: str) -> list[tuple[int, float]]:
    with open(run_dir / "scalars" / f"{name}.csv") as f:
        return [(int(step), float(value)) for step, value in csv.reader(f)]


def read_eval(run_dir: Path) -> list[dict]:
    with open(run_dir / "eval.csv") as f:
        return list(csv.DictReader(f))


def run_capturing(recipe: str, cfg):
    """Train; return the summary, the agent, its loss's and its actor's initial params."""
    seen = {}

    def make_agent(cfg, obs_dim, action_spec):
        agent = RECIPES[recipe].make_agent(cfg, obs_dim, action_spec)
        seen["agent"] = agent
        seen["init"] = {
            name: p.detach().clone() for name, p in agent.loss_module.named_parameters()
        }
        seen["actor"] = [p.detach().clone() for p in agent.actor.parameters()]
        return agent

    summary = common.train(cfg, make_agent)
    return summary, seen["agent"], seen["init"], seen["actor"]


class TestSmoke:
    @pytest.mark.parametrize(
        "recipe, overrides",
        [
            ("vlearn", []),
            ("vlearn", ["loss.critic_loss=vtrace"]),
            ("sac", []),
            ("sac", ["loss.actor_gradient=score_function"]),
            (
                "sac",
                ["loss.actor_gradient=score_function", "loss.actor_actions=replayed"],
            ),
        ],
        ids=["vlearn", "vtrace", "sac", "sac-score-function", "sac-score-replayed"],
    )
    @pytest.mark.parametrize("prioritized", [False, True], ids=["uniform", "per"])
    def test_recipe_smoke_run_learns_and_logs(
        self, tmp_path, recipe, overrides, prioritized
    ):
        cfg = make_cfg(
            recipe, tmp_path, f"replay_buffer.prioritized={prioritized}", *overrides
        )
        summary, agent, init, init_actor = run_capturing(recipe, cfg)
        run_dir = Path(summary["run_dir"])

        # Updates start once the 100 warm-up transitions are in: 3 batches of 50.
        assert summary["frames"] == 800 and summary["updates"] == 150
        rows = read_eval(run_dir)
        assert [int(r["frames"]) for r in rows] == [400, 800]
        assert all(math.isfinite(float(r["return_mean"])) for r in rows)
        loss_keys = [k for g in agent.groups for k in g.loss_keys]
        for key in loss_keys:
            values = read_scalar(run_dir, f"train/{key}")
            assert len(values) == 3 and all(math.isfinite(v) for _, v in values), key
        for name in ("eval/return", "eval/random_policy_return", "time/update"):
            assert (run_dir / "scalars" / f"{name}.csv").exists(), name
        if recipe != "sac":  # Vlearn's critic is checked against Monte-Carlo returns
            errors = read_scalar(run_dir, "eval/value_error")
            assert len(errors) == 2 and all(math.isfinite(v) for _, v in errors)

        # Every optimised parameter moved, and the collector's actor is the trained one.
        for group in agent.groups:
            moved = [
                not torch.equal(p.detach(), init[n])
                for n, p in agent.loss_module.named_parameters()
                if any(p is q for q in group.params)
            ]
            assert moved and all(moved), group.name
        for p, p0 in zip(agent.actor.parameters(), init_actor):
            assert not torch.equal(p.detach(), p0)

    def test_compiled_update_trains_as_the_eager_one(self, tmp_path, monkeypatch):
        """``compile.enabled=true``: the same losses, update batch by update batch (about a
        minute of compiling on CPU)."""
        compiled_fns = []
        compile_ = torch.compile

        def recording_compile(fn, **kwargs):
            compiled_fns.append(fn.__name__)
            return compile_(fn, **kwargs)

        monkeypatch.setattr(torch, "compile", recording_compile)
        runs = {}
        for compiled in (False, True):
            cfg = make_cfg(
                "vlearn",
                tmp_path / str(compiled),
                f"compile.enabled={compiled}",
                "collector.total_frames=600",
            )
            runs[compiled] = Path(common.train(cfg, vlearn_train.make_agent)["run_dir"])
        assert compiled_fns == ["update"]  # only the compiled run compiled, its update
        for key in ("loss_critic", "loss_actor", "loss_trust_region"):
            eager, compiled = (
                read_scalar(runs[c], f"train/{key}") for c in (False, True)
            )
            assert len(eager) == len(compiled) == 2, key
            np.testing.assert_allclose(
                [v for _, v in compiled], [v for _, v in eager], rtol=1e-4, atol=1e-7
            )


class TestWarmup:
    def test_warmup_transitions_carry_uniform_log_density(self, tmp_path):
        cfg = make_cfg("vlearn", tmp_path, "checkpoint.replay_buffer=true")
        common.train(cfg, vlearn_train.make_agent)
        state = torch.load(
            tmp_path / "vlearn" / "checkpoints" / "last.pt", weights_only=False
        )
        rb = common.make_replay_buffer(cfg.replay_buffer, batch_size=8, device="cpu")
        common.load_replay_buffer_state(rb, state["replay_buffer"])
        data = rb[:200]  # 800 frames / 4 = 200 transitions, the first 100 uniform
        log_prob = data["action_log_prob"]
        expected = -math.log(2.0)  # cartpole: one action dim in [-1, 1]
        torch.testing.assert_close(
            log_prob[:100], torch.full_like(log_prob[:100], expected)
        )
        # Policy transitions keep the actor's own log-prob: finite and not uniform.
        assert torch.isfinite(log_prob[100:]).all()
        assert not torch.isclose(log_prob[100:], torch.tensor(expected)).all()
        assert (data["scale"][100:] > 0).all() and (data["scale"][:100] == 0).all()

    def test_uniform_log_density_is_minus_log_box_volume(self):
        env = common.make_environment(make_cfg("sac", Path("/tmp")).env)
        spec = env.action_spec_unbatched
        assert uniform_log_prob(spec) == pytest.approx(-math.log(2.0))


class TestEvaluation:
    def test_value_error_is_zero_for_the_exact_monte_carlo_return(self):
        import numpy as np

        env = common.make_environment(make_cfg("vlearn", Path("/tmp")).env)
        env.set_seed(0)
        gamma = 0.9

        def exact_return_to_go(rollout):  # an independent computation of G_t
            r = rollout["next", "reward"].reshape(-1).double().numpy()
            discounts = gamma ** np.arange(len(r))
            g = [np.sum(r[t:] * discounts[: len(r) - t]) for t in range(len(r))]
            return torch.tensor(g, dtype=torch.float32)

        returns, error = common.evaluate_with_values(
            env, None, exact_return_to_go, episodes=2, max_steps=1000, gamma=gamma
        )
        assert len(returns) == 2 and error == pytest.approx(0.0, abs=1e-3)
        _, offset_error = common.evaluate_with_values(
            env,
            None,
            lambda r: exact_return_to_go(r) + 2.0,
            episodes=1,
            max_steps=1000,
            gamma=gamma,
        )
        assert offset_error == pytest.approx(2.0, abs=1e-3)


class TestCheckpoint:
    def test_resume_after_kill_continues_counters(self, tmp_path):
        """The real CLI, killed after its first checkpoint, then resumed in-process."""
        run_dir = tmp_path / "vlearn"
        overrides = [
            *TINY,
            "collector.total_frames=4000",
            "checkpoint.replay_buffer=true",
            f"logger.run_dir={run_dir}",
            "logger.pbar_interval=60",
        ]
        proc = subprocess.Popen(
            [sys.executable, "-m", "recipes.vlearn.train", *overrides],
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        ckpt = run_dir / "checkpoints" / "last.pt"
        deadline = time.monotonic() + 120
        while not ckpt.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
        _, err = proc.communicate()
        assert ckpt.exists(), err.decode()[-2000:]
        saved = torch.load(ckpt, weights_only=False)["counters"]["frames"]
        assert 0 < saved < 4000

        cfg = make_cfg(
            "vlearn", tmp_path, "collector.total_frames=4000", f"resume={ckpt}"
        )
        summary = vlearn_train.main(cfg)
        assert summary["frames"] == 4000 and summary["run_dir"] == str(run_dir)
        assert summary["updates"] == (4000 - 200) // 4
        frames = [step for step, _ in read_scalar(run_dir, "train/frames")]
        resumed = list(range(saved + 200, 4001, 200))
        assert frames[-len(resumed) :] == resumed
        # the first part's records stay; the resumed part adds its own
        for record in ("config", "versions"):
            assert (run_dir / f"{record}.yaml").exists()
            assert (run_dir / f"{record}_resume.yaml").exists()

    @staticmethod
    def buffer(rb_cfg, obs=None):
        """The recipes' replay buffer, holding ``obs`` as transitions when given."""
        rb = common.make_replay_buffer(rb_cfg, batch_size=8, device="cpu")
        if obs is not None:
            rb.extend(TensorDict({"obs": obs}, [len(obs)]))
        return rb

    @pytest.mark.parametrize("prioritized", [False, True])
    def test_checkpointed_buffer_holds_only_its_rows_and_restores_exactly(
        self, prioritized
    ):
        rb_cfg = make_cfg(
            "vlearn", Path("/tmp"), f"replay_buffer.prioritized={prioritized}"
        ).replay_buffer
        rb = self.buffer(rb_cfg, torch.randn(300, 50))
        if prioritized:
            some = torch.arange(0, 300, 7)
            rb.update_priority(some, torch.rand(len(some)) * 5)
        state = common.replay_buffer_state(rb)
        assert state["_storage"]["filled_rows"].shape == (300,)
        # A 1M-row buffer's own state_dict is its whole capacity (200 MB for these rows).
        size = len(pickle.dumps(state["_storage"]))
        assert size < 300 * 50 * 4 * 2, size

        restored = self.buffer(rb_cfg)
        common.load_replay_buffer_state(restored, state)
        assert len(restored) == 300
        torch.testing.assert_close(restored[:]["obs"], rb[:]["obs"])
        assert restored.state_dict()["_writer"] == rb.state_dict()["_writer"]
        # Same sampling distribution: with the same RNG the same indices come out
        # (TorchRL's prioritized sampler draws from numpy's global RNG on the CPU).
        infos = []
        for buffer in (rb, restored):
            torch.manual_seed(3)
            np.random.seed(3)
            infos.append(buffer.sample(return_info=True)[1])
        info, restored_info = infos
        torch.testing.assert_close(restored_info["index"], info["index"])
        if prioritized:
            torch.testing.assert_close(
                restored_info["priority_weight"], info["priority_weight"]
            )
        # Writing goes on at the saved cursor.
        for buffer in (rb, restored):
            buffer.extend(TensorDict({"obs": torch.ones(2, 50)}, [2]))
        assert len(restored) == 302
        torch.testing.assert_close(restored[:]["obs"], rb[:]["obs"])

    def test_a_whole_capacity_buffer_state_still_loads(self):
        cfg = make_cfg("vlearn", Path("/tmp")).replay_buffer
        rb, restored = self.buffer(cfg, torch.randn(20, 2)), self.buffer(cfg)
        common.load_replay_buffer_state(restored, rb.state_dict())  # TorchRL's own
        assert len(restored) == 20
        torch.testing.assert_close(restored[:]["obs"], rb[:]["obs"])

    def test_buffer_larger_than_the_resumed_runs_capacity_is_named(self):
        rb = self.buffer(
            make_cfg("vlearn", Path("/tmp")).replay_buffer, torch.randn(20, 2)
        )
        small = make_cfg("vlearn", Path("/tmp"), "replay_buffer.size=10").replay_buffer
        with pytest.raises(CheckpointError, match="replay_buffer.size>=20"):
            common.load_replay_buffer_state(
                self.buffer(small), common.replay_buffer_state(rb)
            )

    def test_resume_without_buffer_refills_a_warmup_before_updating(
        self, tmp_path, capsys
    ):
        first = vlearn_train.main(make_cfg("vlearn", tmp_path))  # 800 frames, no buffer
        assert first["updates"] == 150
        ckpt = tmp_path / "vlearn" / "checkpoints" / "last.pt"
        resumed = vlearn_train.main(
            make_cfg(
                "vlearn", tmp_path, "collector.total_frames=2000", f"resume={ckpt}"
            )
        )
        assert "Resumed without a replay buffer" in capsys.readouterr().out
        # Batches of 200 frames (50 transitions, 50 updates) end at 1000, 1200, ..., 2000:
        # the one at 1000 only refills (400 frames of warm-up: updates from 1200 on).
        assert resumed["frames"] == 2000 and resumed["updates"] == 150 + 5 * 50

    def test_corrupt_checkpoint_gives_clear_error(self, tmp_path):
        cfg = make_cfg("sac", tmp_path, "collector.total_frames=400")
        sac_train.main(cfg)
        ckpt = tmp_path / "sac" / "checkpoints" / "last.pt"
        data = ckpt.read_bytes()
        broken = tmp_path / "broken.pt"
        broken.write_bytes(data[: len(data) // 2])
        with pytest.raises(CheckpointError, match="corrupt or not a checkpoint"):
            sac_train.main(make_cfg("sac", tmp_path, f"resume={broken}"))
        with pytest.raises(CheckpointError, match="written by the 'sac' recipe"):
            vlearn_train.main(make_cfg("vlearn", tmp_path, f"resume={ckpt}"))
        # a network change let through on purpose still has to fit the saved weights
        allow = "resume_allow_changes=[network.hidden_sizes]"
        with pytest.raises(CheckpointError, match="does not fit this config"):
            sac_train.main(
                make_cfg(
                    "sac", tmp_path, f"resume={ckpt}", "network.hidden_sizes=[16]", allow
                )
            )
        with pytest.raises(CheckpointError, match="no such checkpoint"):
            sac_train.main(make_cfg("sac", tmp_path, f"resume={tmp_path / 'nope.pt'}"))

    def test_run_checkpoint_is_checked_against_the_recipe_its_config_names(
        self, tmp_path
    ):
        from recipes.common.checkpoints import CHECKPOINT_VERSION, save_checkpoint

        with pytest.raises(FileNotFoundError, match="checkpoints/last.pt"):
            common.load_run_checkpoint(tmp_path)
        state = {"version": CHECKPOINT_VERSION, "algorithm": "vlearn"}
        save_checkpoint(common.last_checkpoint_path(tmp_path), state)
        (tmp_path / "config.yaml").write_text("algorithm: vlearn\n")
        path, loaded = common.load_run_checkpoint(tmp_path)
        assert path == tmp_path / "checkpoints" / "last.pt" and loaded == state
        (tmp_path / "config.yaml").write_text("algorithm: sac\n")
        with pytest.raises(CheckpointError, match="written by the 'vlearn' recipe"):
            common.load_run_checkpoint(tmp_path)


class TestResumeConfig:
    """A resume continues the run it names: options that define the run must match the
    checkpoint's config (a preset changed since, a forgotten override), unless named in
    ``resume_allow_changes``; length, logging, checkpoints and device may change."""

    @staticmethod
    def saved(tmp_path, *overrides):
        return OmegaConf.to_container(
            make_cfg("vlearn", tmp_path, *overrides), resolve=True
        )

    @staticmethod
    def check(saved, tmp_path, *overrides, defaults=None):
        cfg = make_cfg("vlearn", tmp_path, *overrides)
        common.check_resume_config(saved, cfg, "last.pt", defaults)

    def test_a_changed_option_is_refused_with_the_runs_value(self, tmp_path):
        saved = self.saved(tmp_path)
        with pytest.raises(CheckpointError) as err:
            self.check(saved, tmp_path, "projection.mean_bound=0.025", "loss.gamma=0.9")
        message = str(err.value)
        assert "projection.mean_bound: 0.05 in the run, 0.025 now" in message
        assert "loss.gamma: 0.99 in the run, 0.9 now" in message
        # in the config's order
        assert "resume with loss.gamma=0.99 projection.mean_bound=0.05," in message
        assert "resume_allow_changes=[loss.gamma,projection.mean_bound]" in message

    def test_another_preset_is_refused(self, tmp_path):
        with pytest.raises(CheckpointError, match="network.architecture: mlp in the run"):
            self.check(self.saved(tmp_path), tmp_path, "preset=fast")

    def test_length_logging_checkpoints_and_device_may_change(self, tmp_path):
        self.check(
            self.saved(tmp_path),
            tmp_path / "elsewhere",  # another logger.run_dir
            "collector.total_frames=5000",
            "checkpoint.every_frames=1000",
            "logger.backend=none",
            "device=cuda",
            "num_threads=2",
            "compile.enabled=true",
            "resume=last.pt",
        )

    def test_named_options_may_change_on_purpose(self, tmp_path):
        saved = self.saved(tmp_path)
        self.check(
            saved, tmp_path, "optim.actor_lr=1e-4", "resume_allow_changes=[optim.actor_lr]"
        )
        # a section name lets its every option change
        self.check(saved, tmp_path, "loss.gamma=0.9", "resume_allow_changes=[loss]")
        with pytest.raises(CheckpointError, match="loss.gamma"):
            self.check(
                saved, tmp_path, "loss.gamma=0.9", "resume_allow_changes=[optim.actor_lr]"
            )

    def test_allowing_an_option_that_does_not_exist_is_an_error(self, tmp_path):
        with pytest.raises(ValueError, match="optim.actor_lrr: not options"):
            self.check(
                self.saved(tmp_path), tmp_path, "resume_allow_changes=[optim.actor_lrr]"
            )

    def test_an_option_the_checkpoint_predates_is_compared_with_its_default(
        self, tmp_path
    ):
        saved = self.saved(tmp_path)
        del saved["projection"]["mean_bound_reference_dim"]  # written before it existed
        defaults = OmegaConf.to_container(OmegaConf.load(vlearn_train.CONFIG_FILE))
        assert defaults["projection"]["mean_bound_reference_dim"] is None
        self.check(saved, tmp_path, defaults=defaults)
        with pytest.raises(
            CheckpointError, match="mean_bound_reference_dim: null in the run .its default"
        ):
            self.check(
                saved, tmp_path, "projection.mean_bound_reference_dim=6", defaults=defaults
            )
        # without the recipe's defaults there is nothing to compare it with
        self.check(saved, tmp_path, "projection.mean_bound_reference_dim=6")

    def test_a_refused_resume_writes_nothing_into_the_run(self, tmp_path):
        """End to end: the recipe's CLI entry point, a real checkpoint."""
        vlearn_train.main(make_cfg("vlearn", tmp_path))
        run_dir = tmp_path / "vlearn"
        ckpt = run_dir / "checkpoints" / "last.pt"
        before = ckpt.read_bytes()
        resume = (f"resume={ckpt}", "collector.total_frames=1200")
        with pytest.raises(CheckpointError, match="optim.actor_lr: 0.0003 in the run"):
            vlearn_train.main(make_cfg("vlearn", tmp_path, *resume, "optim.actor_lr=1e-4"))
        assert not (run_dir / "config_resume.yaml").exists()
        assert ckpt.read_bytes() == before
        allow = ("optim.actor_lr=1e-4", "resume_allow_changes=[optim.actor_lr]")
        assert vlearn_train.main(make_cfg("vlearn", tmp_path, *resume, *allow))[
            "frames"
        ] == 1200
        assert OmegaConf.load(run_dir / "config_resume.yaml").optim.actor_lr == 1e-4


class TestLogging:
    @pytest.mark.parametrize("recipe", ["vlearn", "sac"])
    def test_behaviour_entropy_is_minus_the_policy_batches_mean_log_prob(
        self, tmp_path, recipe
    ):
        cfg = make_cfg(recipe, tmp_path, "checkpoint.replay_buffer=true")
        common.train(cfg, RECIPES[recipe].make_agent)
        run_dir = tmp_path / recipe
        state = torch.load(run_dir / "checkpoints" / "last.pt", weights_only=False)
        rb = common.make_replay_buffer(cfg.replay_buffer, batch_size=8, device="cpu")
        common.load_replay_buffer_state(rb, state["replay_buffer"])
        log_prob = rb[:200]["action_log_prob"]  # 4 batches of 50; the first 2 uniform
        logged = read_scalar(run_dir, "train/behaviour_entropy")
        # only the policy's batches: the warm-up's uniform density is not the policy's
        assert [step for step, _ in logged] == [600, 800]
        expected = [-log_prob[100:150].mean().item(), -log_prob[150:].mean().item()]
        assert [v for _, v in logged] == pytest.approx(expected, rel=1e-5)

    def test_wandb_offline_run_writes_history(self, tmp_path, monkeypatch):
        pytest.importorskip("wandb")
        monkeypatch.setenv("WANDB_MODE", "offline")
        monkeypatch.setenv("WANDB_SILENT", "true")
        cfg = make_cfg(
            "vlearn", tmp_path, "logger.backend=wandb", "logger.wandb.tags=[test]"
        )
        vlearn_train.main(cfg)
        runs = list((tmp_path / "vlearn" / "wandb").glob("offline-run-*"))
        assert len(runs) == 1
        history = next(runs[0].glob("*.wandb")).read_bytes()
        for key in (
            "train/loss_critic",
            "train/loss_actor",
            "eval/return",
            "time/update",
        ):
            assert key.encode() in history, key

    def test_determinism_same_seed_same_losses(self, tmp_path):
        # 1200 frames: 300 transitions; updates from the 2nd batch on: 250 updates.
        extra = ["collector.total_frames=1200", "eval.every_frames=100000"]
        a = vlearn_train.main(make_cfg("vlearn", tmp_path / "a", *extra))
        b = vlearn_train.main(make_cfg("vlearn", tmp_path / "b", *extra))
        assert a["updates"] == 250
        for key in ("loss_critic", "loss_actor", "loss_trust_region"):
            la = read_scalar(Path(a["run_dir"]), f"train/{key}")
            lb = read_scalar(Path(b["run_dir"]), f"train/{key}")
            assert la == lb and len(la) == 5, key

    def test_run_directory_records_package_versions_and_commit(self, tmp_path):
        """A seed reproduces only on the same software, so each run says what it ran on."""
        summary = vlearn_train.main(
            make_cfg("vlearn", tmp_path, "collector.total_frames=600")
        )
        record = yaml.safe_load((Path(summary["run_dir"]) / "versions.yaml").read_text())
        assert record["packages"]["torch"] == torch.__version__.split("+")[0]
        assert set(record["packages"]) == set(provenance.PACKAGES)
        assert record["python"] == ".".join(map(str, sys.version_info[:3]))
        if (ROOT / ".git").exists():
            head = subprocess.run(
                ["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True
            ).stdout.strip()
            assert record["git_commit"] == head
            assert isinstance(record["git_dirty"], bool)


class TestConfig:
    def test_sweep_parameters_are_valid_overrides(self, tmp_path):
        sweep = yaml.safe_load((ROOT / "recipes" / "vlearn" / "sweep.yaml").read_text())
        assert "recipes.vlearn.train" in sweep["command"]
        assert "${args_no_hyphens}" in sweep["command"]  # key=value: hydra's syntax
        for key, spec in sweep["parameters"].items():
            values = spec.get("values", [spec.get("value")])
            if "min" in spec:
                values = [spec["min"], spec["max"]]
            for value in values:
                cfg = make_cfg("vlearn", tmp_path, f"{key}={value}")
                node = cfg
                for part in key.split("."):
                    node = node[part]
                assert node == value or float(node) == pytest.approx(float(value)), key

    def test_unknown_environment_lists_choices(self):
        cfg = make_cfg("sac", Path("/tmp"), "env.name=cartpole-jump")
        with pytest.raises(ValueError, match="cartpole-swingup"):
            common.make_environment(cfg.env)
        cfg = make_cfg("sac", Path("/tmp"), "env.library=atari")
        with pytest.raises(ValueError, match="dm_control"):
            common.make_environment(cfg.env)

    def test_counts_must_align_with_batches(self, tmp_path):
        cfg = make_cfg("sac", tmp_path, "collector.init_random_frames=300")
        with pytest.raises(ValueError, match="multiple of collector.frames_per_batch"):
            sac_train.main(cfg)


class TestSubnormals:
    SUBNORMAL = 1e-39  # below float32's smallest normal number, 1.2e-38

    @staticmethod
    def doubled(x: float) -> float:
        return float(torch.tensor([x]) * 2)

    @pytest.mark.parametrize("flush", [True, False])
    def test_flush_denormal_flushes_during_the_run_and_not_after(self, tmp_path, flush):
        if not torch.set_flush_denormal(True):
            pytest.skip("this CPU cannot flush subnormals")
        torch.set_flush_denormal(False)
        seen = []

        def make_agent(cfg, obs_dim, action_spec):  # runs inside the training run
            seen.append(self.doubled(self.SUBNORMAL))
            return vlearn_train.make_agent(cfg, obs_dim, action_spec)

        cfg = make_cfg("vlearn", tmp_path, f"flush_denormal={str(flush).lower()}")
        common.train(cfg, make_agent)
        assert seen == [0.0 if flush else pytest.approx(2 * self.SUBNORMAL)]
        assert self.doubled(self.SUBNORMAL) == pytest.approx(2 * self.SUBNORMAL)

    def test_flush_denormal_must_be_a_boolean(self, tmp_path):
        cfg = make_cfg("sac", tmp_path, "flush_denormal=1")
        with pytest.raises(ValueError, match="flush_denormal=1: expected true"):
            sac_train.main(cfg)


class TestNetworkOptions:
    def test_residual_architecture_is_embedding_blocks_layernorm_head(self, tmp_path):
        cfg = make_cfg(
            "vlearn",
            tmp_path,
            "network.architecture=residual",
            "network.hidden_sizes=[16,16]",
            "network.residual_expansion=2",
        )
        net = networks._mlp(5, 3, cfg.network)
        blocks = [m for m in net if isinstance(m, ResidualBlock)]
        assert len(blocks) == 2
        assert isinstance(net[-2], torch.nn.LayerNorm) and net[-1].out_features == 3
        assert blocks[0].body[1].out_features == 32  # widened by the expansion
        # The skip path: a block whose body outputs zero is the identity.
        torch.nn.init.zeros_(blocks[0].body[-1].weight)
        torch.nn.init.zeros_(blocks[0].body[-1].bias)
        x = torch.randn(4, 16)
        torch.testing.assert_close(blocks[0](x), x)

    def test_residual_architecture_rejects_unequal_widths(self, tmp_path):
        cfg = make_cfg(
            "vlearn",
            tmp_path,
            "network.architecture=residual",
            "network.hidden_sizes=[16,32]",
        )
        with pytest.raises(ValueError, match=r"equal widths.*\[16, 32\]"):
            networks._mlp(5, 3, cfg.network)

    def test_residual_critic_with_unequal_widths_names_the_critic_key(self, tmp_path):
        cfg = make_cfg(
            "vlearn",
            tmp_path,
            "network.architecture=residual",
            "network.hidden_sizes=[16]",
            "network.critic_hidden_sizes=[16,32]",
        )
        with pytest.raises(ValueError, match=r"\[16, 32\].*network\.critic_hidden_sizes"):
            common.make_critic(cfg.network, 5)

    @pytest.mark.parametrize("recipe", ["vlearn", "sac"])
    def test_critic_hidden_sizes_widen_the_critics_only(self, tmp_path, recipe):
        from torchrl.data import Bounded

        cfg = make_cfg(
            recipe,
            tmp_path,
            "network.architecture=residual",
            "network.hidden_sizes=[16]",
            "network.critic_hidden_sizes=[24,24]",
        )
        summary = RECIPES[recipe].main(cfg)
        assert math.isfinite(summary["final_eval_return"])
        action_dim = None if recipe == "vlearn" else 1
        critic = common.make_critic(cfg.network, 5, action_dim)
        actor = common.make_actor(cfg.network, 5, Bounded(-1.0, 1.0, shape=(1,)))
        critic_blocks = [m for m in critic.modules() if isinstance(m, ResidualBlock)]
        actor_blocks = [m for m in actor.modules() if isinstance(m, ResidualBlock)]
        assert [b.body[0].normalized_shape for b in critic_blocks] == [(24,), (24,)]
        assert [b.body[0].normalized_shape for b in actor_blocks] == [(16,)]

    def test_critic_hidden_sizes_must_be_a_list(self, tmp_path):
        cfg = make_cfg("vlearn", tmp_path, "network.critic_hidden_sizes=256")
        with pytest.raises(ValueError, match="critic_hidden_sizes=256: expected a list"):
            common.make_critic(cfg.network, 5)

    def test_unknown_architecture_names_the_choices(self, tmp_path):
        cfg = make_cfg("vlearn", tmp_path, "network.architecture=transformer")
        with pytest.raises(ValueError, match=r"'transformer'.*'mlp', 'residual'"):
            networks._mlp(5, 3, cfg.network)

    @pytest.mark.parametrize("recipe", ["vlearn", "sac"])
    def test_observation_norm_run_keeps_raw_data_and_checkpoints_statistics(
        self, tmp_path, recipe
    ):
        cfg = make_cfg(
            recipe,
            tmp_path,
            "network.observation_norm=true",
            "network.architecture=residual",
            "network.hidden_sizes=[32]",
            "checkpoint.replay_buffer=true",
        )
        summary = RECIPES[recipe].main(cfg)
        assert summary["updates"] == 150 and math.isfinite(summary["final_eval_return"])
        state = torch.load(
            tmp_path / recipe / "checkpoints" / "last.pt", weights_only=False
        )
        rb = common.make_replay_buffer(cfg.replay_buffer, batch_size=8, device="cpu")
        common.load_replay_buffer_state(rb, state["replay_buffer"])
        stored = rb[:200]["observation"].double()  # every transition of the run
        stats = state["observation_norm"]
        # The statistics are those of the raw stored observations: the buffer was
        # never written with normalised values.
        assert stats["count"] == 200
        torch.testing.assert_close(stats["loc"], stored.mean(0))
        torch.testing.assert_close(stats["var"], stored.var(0, unbiased=False))

    @pytest.mark.parametrize("recipe", ["vlearn", "sac"])
    def test_state_independent_std_is_one_learned_scale_for_every_state(
        self, tmp_path, recipe
    ):
        cfg = make_cfg(recipe, tmp_path, "network.state_dependent_std=false")
        summary, agent, _, init_actor = run_capturing(recipe, cfg)
        assert math.isfinite(summary["final_eval_return"])
        names = [name for name, _ in agent.actor.named_parameters()]
        (index,) = [i for i, n in enumerate(names) if "state_independent_scale" in n]
        learned = list(agent.actor.parameters())[index]
        assert not torch.equal(learned, init_actor[index])  # the std was trained
        obs_dim = next(m for m in agent.actor.modules() if isinstance(m, nn.Linear))
        states = TensorDict(
            {"observation": torch.randn(5, obs_dim.in_features)}, batch_size=[5]
        )
        with torch.no_grad():
            scale = agent.actor(states)["scale"]
        assert scale.shape == (5, learned.shape[-1])
        torch.testing.assert_close(scale, scale[:1].expand_as(scale), rtol=0, atol=0)

    def test_state_dependent_std_must_be_a_boolean(self, tmp_path):
        cfg = make_cfg("vlearn", tmp_path, "network.state_dependent_std=maybe")
        with pytest.raises(ValueError, match="network.state_dependent_std='maybe'"):
            vlearn_train.main(cfg)

    def test_observation_norm_must_be_a_boolean(self, tmp_path):
        # before, any truthy string (even "false" quoted, or "no") switched the norm on
        cfg = make_cfg("vlearn", tmp_path, "network.observation_norm=no")
        with pytest.raises(ValueError, match="network.observation_norm='no'"):
            vlearn_train.main(cfg)

    @pytest.mark.parametrize("trained_with", [False, True], ids=["raw", "normalised"])
    def test_resume_with_the_other_observation_norm_is_refused(
        self, tmp_path, trained_with
    ):
        norm = f"network.observation_norm={str(trained_with).lower()}"
        other = f"network.observation_norm={str(not trained_with).lower()}"
        common.train(make_cfg("vlearn", tmp_path, norm), vlearn_train.make_agent)
        ckpt = tmp_path / "vlearn" / "checkpoints" / "last.pt"
        cfg = make_cfg(
            "vlearn", tmp_path, "collector.total_frames=1200", other, f"resume={ckpt}"
        )
        with pytest.raises(CheckpointError, match=f"resume with {norm}"):
            vlearn_train.main(cfg)


class TestPresets:
    SPEC_KEYS = {
        "network.architecture": "mlp",
        "network.hidden_sizes": [256, 256],
        "network.observation_norm": False,
        "loss.old_policy_tau": 5.0e-3,
        "loss.critic_loss": "wis",
        "projection.kind": "kl",
        "projection.mean_bound": 0.05,
        "projection.cov_bound": 5.0e-3,
        "projection.bounds_per_action_dim": False,
        "projection.mean_bound_reference_dim": None,
        "optim.batch_size": 256,
        "optim.utd_ratio": 1.0,
    }

    @staticmethod
    def compose_preset(*overrides):
        with initialize_config_dir(
            str(ROOT / "recipes" / "vlearn"), version_base="1.3"
        ):
            return compose("config", overrides=list(overrides))

    @staticmethod
    def get(cfg, dotted):
        from omegaconf import OmegaConf

        value = OmegaConf.select(cfg, dotted)
        return list(value) if OmegaConf.is_list(value) else value

    def test_default_is_the_paper_preset_with_spec_values(self):
        default, paper = self.compose_preset(), self.compose_preset("preset=paper")
        assert default == paper
        for key, value in self.SPEC_KEYS.items():
            assert self.get(paper, key) == value, key

    def test_fast_preset_changes_the_paper_and_yields_to_overrides(self):
        fast = self.compose_preset("preset=fast")
        assert fast != self.compose_preset()
        assert self.get(fast, "network.observation_norm") is True
        assert self.get(fast, "loss.critic_lambda") == 0.95
        assert self.get(fast, "replay_buffer.slice_len") == 8
        assert self.get(fast, "network.state_dependent_std") is False
        assert self.get(fast, "optim.actor_lr") == 1.0e-4
        assert self.get(fast, "projection.mean_bound_reference_dim") == 6
        override = self.compose_preset("preset=fast", "loss.old_policy_tau=0.01")
        assert self.get(override, "loss.old_policy_tau") == 0.01


class TestTargetUpdater:
    @staticmethod
    def make(tmp_path, *overrides):
        from torchrl.data import Bounded

        cfg = make_cfg("vlearn", tmp_path, *overrides)
        spec = Bounded(-1.0, 1.0, shape=(2,))
        agent = vlearn_train.make_agent(cfg, 3, spec)
        return agent.loss_module, agent.target_updater

    @staticmethod
    def perturb(loss):
        with torch.no_grad():
            loss.actor_network_params.data.apply_(lambda p: p.add_(1.0))

    def test_hard_copy_every_k_updates_and_not_between(self, tmp_path):
        loss, updater = self.make(tmp_path, "loss.old_policy_hard_copy_every=3")
        old, current = loss.target_actor_network_params, loss.actor_network_params
        for step in range(1, 7):
            self.perturb(loss)
            updater.step()
            same = all(
                torch.equal(a, b)
                for a, b in zip(old.values(True, True), current.values(True, True))
            )
            assert same == (step % 3 == 0), step

    def test_hard_copy_phase_survives_the_state_dict(self, tmp_path):
        loss, updater = self.make(tmp_path, "loss.old_policy_hard_copy_every=3")
        updater.step()
        updater.step()
        _, resumed = self.make(tmp_path, "loss.old_policy_hard_copy_every=3")
        resumed.load_state_dict(updater.state_dict())
        assert resumed.updates == 2

    @staticmethod
    def assert_one_step_moves_by(rate, updater, online, target):
        """One ``updater.step()`` moves ``target`` by ``rate`` of its way to ``online``."""
        with torch.no_grad():  # targets start as copies: make them differ
            online.data.apply_(lambda p: p.add_(1.0))
        before, current = target.data.clone(), online.data.clone()
        updater.step()
        expected = before.apply(lambda t, c: t + rate * (c - t), current)
        for a, b in zip(target.values(True, True), expected.values(True, True)):
            torch.testing.assert_close(a.data, b)

    def test_polyak_old_policy_moves_by_tau_pi(self, tmp_path):
        loss, updater = self.make(tmp_path, "loss.old_policy_tau=0.25")
        self.assert_one_step_moves_by(
            0.25, updater, loss.actor_network_params, loss.target_actor_network_params
        )

    def test_polyak_critic_targets_move_by_tau(self, tmp_path):
        loss, updater = self.make(tmp_path, "optim.tau=0.25")
        self.assert_one_step_moves_by(
            0.25, updater, loss.value_network_params, loss.target_value_network_params
        )

    @pytest.mark.parametrize("recipe", ["vlearn", "sac"])
    @pytest.mark.parametrize("value", ["0", "-0.1", "1.5", "true"])
    def test_target_rate_must_be_in_zero_one(self, tmp_path, recipe, value):
        # 0 freezes the targets at their first copy, > 1 overshoots: neither is an error
        # of TorchRL's SoftUpdate (tau=0) or one that names the option
        cfg = make_cfg(recipe, tmp_path, f"optim.tau={value}")
        with pytest.raises(ValueError, match=rf"(?i)optim.tau={value}.*\(0, 1\]"):
            (vlearn_train if recipe == "vlearn" else sac_train).main(cfg)

    @pytest.mark.parametrize("value", ["0", "2"])
    def test_old_policy_rate_must_be_in_zero_one(self, tmp_path, value):
        with pytest.raises(ValueError, match=rf"loss.old_policy_tau={value}.*\(0, 1\]"):
            self.make(tmp_path, f"loss.old_policy_tau={value}")

    def test_hard_copy_ignores_the_old_policy_rate(self, tmp_path):
        _, updater = self.make(
            tmp_path, "loss.old_policy_tau=0", "loss.old_policy_hard_copy_every=3"
        )
        assert updater.hard_copy_every == 3

    @pytest.mark.parametrize("value", ["-1", "2.5", "true"])
    def test_hard_copy_every_must_be_a_count(self, tmp_path, value):
        with pytest.raises(ValueError, match=rf"(?i)old_policy_hard_copy_every={value}"):
            self.make(tmp_path, f"loss.old_policy_hard_copy_every={value}")


class TestUpdatesPerStep:
    def test_utd_ratio_sets_the_gradient_steps_per_policy_step(self, tmp_path):
        cfg = make_cfg("vlearn", tmp_path, "optim.utd_ratio=2")
        summary = vlearn_train.main(cfg)
        # TINY: 50 policy steps per 200-frame batch; batches 2-4 (from 400 frames) update
        assert summary["updates"] == 2 * 50 * 3
        ckpt = torch.load(
            tmp_path / "vlearn" / "checkpoints" / "last.pt", weights_only=False
        )
        for group in ("actor", "critic"):
            state = ckpt["optimizers"][group]["state"].values()
            assert {float(s["step"]) for s in state} == {summary["updates"]}

    @pytest.mark.parametrize("value", ["0", "0.01", "1.01"])
    def test_utd_ratio_must_give_whole_steps_per_batch(self, tmp_path, value):
        # 0, 0.5 and 50.5 steps per 50-step batch: none is a whole number >= 1
        cfg = make_cfg("vlearn", tmp_path, f"optim.utd_ratio={value}")
        with pytest.raises(ValueError, match=r"optim.utd_ratio=.*multiple of 1/50"):
            vlearn_train.main(cfg)


class TestCriticUpdates:
    def test_critic_steps_critic_updates_times_per_actor_step(self, tmp_path):
        cfg = make_cfg("vlearn", tmp_path, "optim.critic_updates=3")
        summary = vlearn_train.main(cfg)
        ckpt = torch.load(
            tmp_path / "vlearn" / "checkpoints" / "last.pt", weights_only=False
        )

        def adam_steps(group: str) -> set[float]:
            state = ckpt["optimizers"][group]["state"].values()
            return {float(s["step"]) for s in state}

        assert adam_steps("actor") == {summary["updates"]}
        assert adam_steps("critic") == {3 * summary["updates"]}
        assert read_scalar(tmp_path / "vlearn", "train/loss_critic_only_steps")

    def test_critic_only_step_moves_critics_and_targets_but_not_the_policies(
        self, tmp_path
    ):
        from torchrl.data import Bounded
        from conftest import ACT_DIM, make_batch, OBS_DIM

        cfg = make_cfg("vlearn", tmp_path, "optim.critic_updates=2")
        spec = Bounded(-1.0, 1.0, shape=(ACT_DIM,))
        agent = vlearn_train.make_agent(cfg, OBS_DIM, spec)
        loss = agent.loss_module
        with torch.no_grad():  # the old policy starts as a copy: make them differ
            loss.actor_network_params.data.apply_(lambda p: p.add_(0.1))
        names = (
            "actor_network_params",
            "target_actor_network_params",
            "value_network_params",
            "target_value_network_params",
        )
        before = {n: getattr(loss, n).data.clone() for n in names}
        step = loop._make_critic_update(agent, 40.0, None, prioritized=False)
        batch = make_batch(agent.actor, batch_size=16)
        step(batch)

        def moved(name):
            return not all(
                torch.equal(a, b)
                for a, b in zip(
                    getattr(loss, name).values(True, True),
                    before[name].values(True, True),
                )
            )

        assert [moved(n) for n in names] == [False, False, True, True]
        assert batch.get("td_error").shape == (16,)

    @pytest.mark.parametrize("value", ["0", "1.5", "true"])
    def test_critic_updates_must_be_a_positive_integer(self, tmp_path, value):
        cfg = make_cfg("vlearn", tmp_path, f"optim.critic_updates={value}")
        with pytest.raises(ValueError, match="optim.critic_updates"):
            vlearn_train.main(cfg)

    def test_recipe_without_a_critic_only_loss_refuses_critic_updates(self, tmp_path):
        cfg = make_cfg("sac", tmp_path, "+optim.critic_updates=2")
        with pytest.raises(ValueError, match="no critic-only loss"):
            sac_train.main(cfg)


def test_vlearn_recipe_passes_the_policy_gradient_estimator_to_the_loss(tmp_path):
    loss, _ = make_vlearn_loss(
        tmp_path, "loss.policy_gradient=dual_clip", "loss.dual_clip=2.5"
    )
    assert (loss.policy_gradient, loss.dual_clip) == ("dual_clip", 2.5)


def test_vlearn_recipe_passes_the_ensemble_reduction_to_the_loss(tmp_path):
    loss, _ = make_vlearn_loss(
        tmp_path,
        "loss.ensemble_reduction=pessimistic",
        "loss.ensemble_pessimism=0.5",
        "loss.advantage_ensemble_reduction=mean",
    )
    assert (
        loss.ensemble_reduction,
        float(loss.ensemble_pessimism),
        loss.advantage_ensemble_reduction,
    ) == ("pessimistic", 0.5, "mean")


def transitions(traj_ids, steps, done_at=()):
    """Flat collector rows: trajectory ids, step counts, rewards = 10 id + step."""
    ids = torch.tensor(traj_ids)
    step = torch.tensor(steps)
    done = torch.zeros(len(steps), 1, dtype=torch.bool)
    for i in done_at:
        done[i] = True
    return TensorDict(
        {
            "observation": torch.randn(len(steps), 4),
            "step_count": step.unsqueeze(-1),
            ("collector", "traj_ids"): ids,
            ("next", "reward"): (10.0 * ids + step).float().unsqueeze(-1),
            ("next", "done"): done,
            ("next", "terminated"): done.clone(),
        },
        [len(steps)],
    )


class TestEpisodeRecorder:
    def test_reassembles_interleaved_episodes_across_batches_in_step_order(self):
        recorder = EpisodeRecorder()
        # two environments' trajectories 1 and 2, interleaved, over two batches
        assert recorder.add(transitions([1, 2, 1, 2], [0, 0, 1, 1])) == []
        finished = recorder.add(transitions([2, 1, 2, 1], [2, 2, 3, 3], done_at=[3]))
        assert len(finished) == 1
        rewards = finished[0]["next", "reward"].reshape(-1).tolist()
        assert rewards == [10.0, 11.0, 12.0, 13.0]  # trajectory 1, steps 0 to 3
        later = recorder.add(transitions([2], [4], done_at=[0]))
        assert later[0]["next", "reward"].reshape(-1).tolist() == [20, 21, 22, 23, 24]

    def test_skips_an_episode_it_did_not_see_from_its_first_step(self):
        recorder = EpisodeRecorder()
        # trajectory 5 began before recording (e.g. in the random warm-up)
        assert recorder.add(transitions([5, 5, 6], [7, 8, 0], done_at=[1])) == []
        finished = recorder.add(transitions([6], [1], done_at=[0]))
        assert [len(e) for e in finished] == [2]


class TestAdaptivePessimism:
    def test_rate_needs_the_pessimistic_reduction(self, tmp_path):
        with pytest.raises(ValueError, match="loss.ensemble_reduction=pessimistic"):
            make_vlearn_loss(tmp_path, "loss.ensemble_pessimism_rate=0.1")

    @pytest.mark.parametrize("value", ["-0.1", "1.5", "true"])
    def test_rate_must_be_in_zero_to_one(self, tmp_path, value):
        with pytest.raises(ValueError, match="loss.ensemble_pessimism_rate"):
            make_vlearn_loss(
                tmp_path,
                "loss.ensemble_reduction=pessimistic",
                "loss.ensemble_pessimism=1.0",
                f"loss.ensemble_pessimism_rate={value}",
            )

    def test_off_by_default(self, tmp_path):
        cfg = make_cfg("vlearn", tmp_path)
        from torchrl.data import Bounded

        agent = vlearn_train.make_agent(cfg, 4, Bounded(-1.0, 1.0, shape=(3,)))
        assert agent.episode_hook is None

    def test_each_policy_episode_moves_the_checkpointed_pessimism(self, tmp_path):
        # 1000-frame cartpole episodes: the first holds the 400 warm-up frames and is
        # skipped, the second (frames 1000-2000) is the policy's
        cfg = make_cfg(
            "vlearn",
            tmp_path,
            "collector.total_frames=2000",
            "eval.every_frames=2000",
            "checkpoint.every_frames=2000",
            "loss.ensemble_reduction=pessimistic",
            "loss.ensemble_pessimism=1.0",
            "loss.ensemble_pessimism_rate=0.5",
        )
        summary = vlearn_train.main(cfg)
        run_dir = Path(summary["run_dir"])
        [(step, beta)] = read_scalar(run_dir, "train/ensemble_pessimism")
        [(_, error_mean)] = read_scalar(run_dir, "train/episode_value_error_mean")
        [(_, spread)] = read_scalar(run_dir, "train/episode_ensemble_spread")
        assert step == 2000
        target = min(max(error_mean / spread, 0.0), 1.0)
        assert beta == pytest.approx(1.0 + 0.5 * (target - 1.0), abs=1e-5)
        state = torch.load(run_dir / "checkpoints" / "last.pt", weights_only=False)
        assert state["loss"]["ensemble_pessimism"].item() == pytest.approx(beta)
        panels = diagnostics.read_diagnostics(run_dir)
        assert panels["ensemble pessimism beta"][1].tolist() == pytest.approx([beta])
        assert "value error on training episodes" in panels


def test_vlearn_recipe_reduces_the_advantage_as_the_target_by_default(tmp_path):
    loss, _ = make_vlearn_loss(tmp_path, "loss.ensemble_reduction=mean")
    assert loss.advantage_ensemble_reduction == "mean"


class TestEntropyControl:

    def test_off_by_default(self, tmp_path):
        loss, _ = make_vlearn_loss(tmp_path)
        assert loss.projection.projection.entropy_control is None

    def test_bounds_are_per_action_dimension_and_start_at_the_initial_policy(
        self, tmp_path
    ):
        loss, _ = make_vlearn_loss(
            tmp_path,
            "projection.entropy.enabled=true",
            "projection.entropy.target=-0.5",
            "network.default_policy_scale=0.5",
            action_dim=3,
        )
        control = loss.projection.projection.entropy_control
        assert control.target == pytest.approx(-1.5)
        per_dim = 0.5 * math.log(2 * math.pi * math.e) + math.log(0.5)
        assert control.initial == pytest.approx(3 * per_dim)

    def test_each_joint_update_advances_the_schedule(self, tmp_path):
        loss, updater = make_vlearn_loss(tmp_path, "projection.entropy.enabled=true")
        for _ in range(3):
            updater.step()
        assert int(loss.projection.projection.entropy_step) == 3
        updater.step_critic()  # a critic-only step is not a policy update
        assert int(loss.projection.projection.entropy_step) == 3

    def test_equality_sets_the_projected_policys_entropy(self, tmp_path):
        cfg = make_cfg(
            "vlearn",
            tmp_path,
            "projection.entropy.enabled=true",
            "projection.entropy.equality=true",
            "projection.entropy.schedule=constant",
            "projection.entropy.target=-1.0",
        )
        vlearn_train.main(cfg)
        entropy = read_scalar(tmp_path / "vlearn", "train/entropy")
        assert entropy  # cartpole: one action dimension
        for _, value in entropy:
            assert value == pytest.approx(-1.0, abs=1e-4)


class TestTrustRegionBounds:

    def test_trust_region_bounds_bind_the_whole_distance_by_default(self, tmp_path):
        loss, _ = make_vlearn_loss(tmp_path, action_dim=3)
        proj = loss.projection.projection
        assert (proj.mean_bound, proj.cov_bound) == (0.05, 0.005)

    def test_trust_region_bounds_per_action_dimension_scale_with_it(self, tmp_path):
        loss, _ = make_vlearn_loss(
            tmp_path, "projection.bounds_per_action_dim=true", action_dim=3
        )
        proj = loss.projection.projection
        assert proj.mean_bound == pytest.approx(0.15)
        assert proj.cov_bound == pytest.approx(0.015)

    def test_bounds_per_action_dim_must_be_a_boolean(self, tmp_path):
        with pytest.raises(ValueError, match="projection.bounds_per_action_dim=1"):
            make_vlearn_loss(tmp_path, "projection.bounds_per_action_dim=1")

    @pytest.mark.parametrize("action_dim", [1, 6, 38])
    def test_mean_bound_scales_with_the_square_root_of_the_action_dimension(
        self, tmp_path, action_dim
    ):
        loss, _ = make_vlearn_loss(
            tmp_path,
            "projection.mean_bound=0.025",
            "projection.mean_bound_reference_dim=6",
            action_dim=action_dim,
        )
        proj = loss.projection.projection
        assert proj.mean_bound == pytest.approx(0.025 * (action_dim / 6) ** 0.5)
        assert proj.cov_bound == 0.005  # the covariance bound is left as it is

    def test_mean_bound_at_its_reference_dimension_is_the_configured_number(
        self, tmp_path
    ):
        # bit for bit: runs with the bound given as a number are the option's runs
        loss, _ = make_vlearn_loss(
            tmp_path,
            "projection.mean_bound=0.025",
            "projection.mean_bound_reference_dim=6",
            action_dim=6,
        )
        assert loss.projection.projection.mean_bound == 0.025

    @pytest.mark.parametrize("action_dim, bound", [(6, 0.025), (38, 0.05)])
    def test_fast_preset_gives_six_and_38_dimensions_their_measured_mean_bounds(
        self, tmp_path, action_dim, bound
    ):
        loss, _ = make_vlearn_loss(tmp_path, "preset=fast", action_dim=action_dim)
        assert loss.projection.projection.mean_bound == bound

    def test_mean_bound_dim_power_fitted_to_two_tasks_gives_each_its_bound(
        self, tmp_path
    ):
        # preset=fast's power: 0.025 at 6 action dimensions, 0.05 at 38, bit for bit
        power = math.log(2) / math.log(38 / 6)
        bounds = {}
        for action_dim in (6, 21, 38):
            loss, _ = make_vlearn_loss(
                tmp_path,
                "projection.mean_bound=0.025",
                "projection.mean_bound_reference_dim=6",
                f"projection.mean_bound_dim_power={power!r}",
                action_dim=action_dim,
            )
            bounds[action_dim] = loss.projection.projection.mean_bound
        assert bounds[6] == 0.025 and bounds[38] == 0.05
        assert bounds[21] == pytest.approx(0.025 * 3.5**power)

    @pytest.mark.parametrize("power", ["-0.5", "1.5", "true", "half"])
    def test_mean_bound_dim_power_must_lie_in_the_unit_interval(self, tmp_path, power):
        with pytest.raises(ValueError, match="projection.mean_bound_dim_power="):
            make_vlearn_loss(
                tmp_path,
                "projection.mean_bound_reference_dim=6",
                f"projection.mean_bound_dim_power={power}",
            )

    @pytest.mark.parametrize("reference", ["0", "2.5", "true"])
    def test_mean_bound_reference_dim_must_be_a_positive_integer(
        self, tmp_path, reference
    ):
        with pytest.raises(ValueError, match="projection.mean_bound_reference_dim="):
            make_vlearn_loss(
                tmp_path, f"projection.mean_bound_reference_dim={reference}"
            )

    def test_mean_bound_cannot_scale_both_by_a_power_and_linearly(self, tmp_path):
        with pytest.raises(ValueError, match="bounds_per_action_dim=true"):
            make_vlearn_loss(
                tmp_path,
                "projection.mean_bound_reference_dim=6",
                "projection.bounds_per_action_dim=true",
            )


class TestTrajectorySlices:
    SLICES = ("replay_buffer.slice_len=8", "loss.advantage_lambda=0.95")

    def test_off_policy_gae_trains_on_slices_of_consecutive_steps(
        self, tmp_path, monkeypatch
    ):
        shapes = []
        forward = VLearnLoss.forward

        def recording_forward(self, batch):
            shapes.append(tuple(batch.batch_size))
            return forward(self, batch)  # its own check: step t's s' is step t+1's s

        monkeypatch.setattr(VLearnLoss, "forward", recording_forward)
        cfg = make_cfg("vlearn", tmp_path, "collector.num_envs=2", *self.SLICES)
        summary = common.train(cfg, vlearn_train.make_agent)
        assert summary["updates"] == 150 and set(shapes) == {(4, 8)}
        values = read_scalar(Path(summary["run_dir"]), "train/loss_actor")
        assert len(values) == 3 and all(math.isfinite(v) for _, v in values)

    def test_resumed_run_gives_its_trajectories_new_ids(self, tmp_path):
        overrides = (*self.SLICES, "checkpoint.replay_buffer=true")
        common.train(make_cfg("vlearn", tmp_path, *overrides), vlearn_train.make_agent)
        ckpt = tmp_path / "vlearn" / "checkpoints" / "last.pt"
        first = torch.load(ckpt, weights_only=False)["replay_buffer"]
        first_ids = first["_storage"]["filled_rows"]["collector", "traj_ids"]
        resume = (f"resume={ckpt}", "collector.total_frames=1200")
        cfg = make_cfg("vlearn", tmp_path, *overrides, *resume)
        # the new collector counts from 0 again; the sampler refuses repeated ids
        assert common.train(cfg, vlearn_train.make_agent)["frames"] == 1200
        rows = torch.load(ckpt, weights_only=False)["replay_buffer"]["_storage"]
        ids = rows["filled_rows"]["collector", "traj_ids"]
        assert torch.equal(ids[: len(first_ids)], first_ids)
        assert ids[len(first_ids) :].min() > first_ids.max()

    @pytest.mark.parametrize("option", ["advantage_lambda", "critic_lambda"])
    def test_lambda_without_slices_names_the_missing_key(self, tmp_path, option):
        with pytest.raises(ValueError, match=rf"loss.{option}=0.95.*slice_len"):
            make_vlearn_loss(tmp_path, f"loss.{option}=0.95")

    def test_critic_lambda_trains_on_slices(self, tmp_path):
        overrides = ("replay_buffer.slice_len=8", "loss.critic_lambda=0.9")
        summary = common.train(
            make_cfg("vlearn", tmp_path, *overrides), vlearn_train.make_agent
        )
        values = read_scalar(Path(summary["run_dir"]), "train/loss_critic")
        assert summary["updates"] == 150
        assert values and all(math.isfinite(v) for _, v in values)

    @pytest.mark.parametrize(
        "overrides, match",
        [
            (["replay_buffer.slice_len=5"], "divisor of optim.batch_size=8"),
            (
                ["replay_buffer.slice_len=4", "replay_buffer.prioritized=true"],
                "prioritized=true is not supported",
            ),
        ],
        ids=["not-a-divisor", "prioritized"],
    )
    def test_slice_buffer_refuses_what_it_cannot_sample(
        self, tmp_path, overrides, match
    ):
        rb_cfg = make_cfg("vlearn", tmp_path, *overrides).replay_buffer
        with pytest.raises(ValueError, match=match):
            common.make_replay_buffer(rb_cfg, batch_size=8, device="cpu")
