"""Evaluating and watching a trained run from its checkpoint (``recipes/evaluate.py``)."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_vlearn.modules import NormalizedObservation

from recipes import evaluate
from recipes.common import loop, make_environment
from recipes.common.trained import load_trained_run
from recipes.common.video import RenderError, write_video
from recipes.vlearn import train as vlearn_train
from tests.test_recipes import make_cfg, run_capturing

# Short evaluation episodes: the video test renders every step.
SHORT = ("eval.max_episode_steps=40",)


def observations(cfg, n=16):
    env = make_environment(cfg.env)
    env.set_seed(0)
    rollout = env.rollout(n)
    env.close()
    return rollout.select("observation")


def deterministic_action(policy, obs):
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        return policy(obs.clone())["action"]


@pytest.mark.parametrize("recipe", ["vlearn", "sac"])
def test_loaded_policy_acts_as_the_trained_one(tmp_path, recipe):
    cfg = make_cfg(recipe, tmp_path)
    summary, agent, _, initial_actor = run_capturing(recipe, cfg)
    run = load_trained_run(summary["run_dir"])
    obs = observations(cfg)
    trained = agent.eval_policy or agent.actor
    torch.testing.assert_close(
        deterministic_action(run.eval_policy, obs), deterministic_action(trained, obs)
    )
    assert run.frames == summary["frames"]
    # the checkpoint's weights, not a fresh initialisation
    assert any(
        not torch.equal(p, p0)
        for p, p0 in zip(run.agent.actor.parameters(), initial_actor)
    )


def test_loaded_policy_normalises_observations_as_the_run_did(tmp_path, monkeypatch):
    made = {}

    def capture_norm(*args, **kwargs):
        made["norm"] = make_norm(*args, **kwargs)
        return made["norm"]

    make_norm = loop.make_observation_norm
    monkeypatch.setattr(loop, "make_observation_norm", capture_norm)
    cfg = make_cfg("vlearn", tmp_path, "network.observation_norm=true")
    summary, agent, _, _ = run_capturing("vlearn", cfg)
    run = load_trained_run(summary["run_dir"])
    obs = observations(cfg)
    trained = NormalizedObservation(agent.eval_policy, made["norm"])
    torch.testing.assert_close(
        deterministic_action(run.eval_policy, obs), deterministic_action(trained, obs)
    )
    # without the run's statistics the same weights act differently
    assert run.obs_norm is not None
    fresh = NormalizedObservation(
        agent.eval_policy, make_norm(cfg.network, obs["observation"].shape[-1], "cpu")
    )
    assert not torch.allclose(
        deterministic_action(fresh, obs), deterministic_action(trained, obs)
    )


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    tmp_path = tmp_path_factory.mktemp("evaluate")
    return vlearn_train.main(make_cfg("vlearn", tmp_path, *SHORT))


def test_evaluation_of_a_checkpoint_is_repeatable(trained_run):
    first = evaluate.evaluate_run(trained_run["run_dir"], episodes=3)
    again = evaluate.evaluate_run(trained_run["run_dir"], episodes=3)
    assert len(first["returns"]) == 3
    assert first["returns"] == again["returns"]
    other_seed = evaluate.evaluate_run(trained_run["run_dir"], episodes=3, seed=1)
    assert other_seed["returns"] != first["returns"]


def test_video_is_the_first_evaluation_episode_rendered(trained_run, tmp_path):
    from PIL import Image

    try:
        out = evaluate.evaluate_run(
            trained_run["run_dir"], episodes=2, video=tmp_path / "policy.gif"
        )
    except RenderError as err:
        pytest.skip(f"no OpenGL backend for MuJoCo here: {err}")
    assert out["video_return"] == pytest.approx(out["returns"][0], abs=1e-4)
    with Image.open(out["video"]) as gif:
        assert gif.n_frames == out["video_frames"] == 40 + 1  # the reset state first
        first = torch.tensor(list(gif.convert("L").getdata()), dtype=torch.float)
        gif.seek(gif.n_frames - 1)
        last = torch.tensor(list(gif.convert("L").getdata()), dtype=torch.float)
    assert first.std() > 0  # a picture, not a blank frame
    assert not torch.equal(first, last)  # the pole moved
    # dm_control's cartpole steps 0.01 s, four frames per policy step
    assert out["video_fps"] == pytest.approx(25.0)


def test_cli_prints_the_returns_and_the_runs_own_last_evaluation(trained_run, capsys):
    evaluate.main([trained_run["run_dir"], "--episodes", "2"])
    printed = capsys.readouterr().out
    assert "return over 2 episodes" in printed
    assert "the run's last evaluation" in printed


def test_bad_requests_are_refused_with_what_to_do(tmp_path, trained_run):
    with pytest.raises(ValueError, match="episodes=0"):
        evaluate.evaluate_run(trained_run["run_dir"], episodes=0)
    with pytest.raises(ValueError, match=r"\.gif"):
        evaluate.evaluate_run(trained_run["run_dir"], video=tmp_path / "policy.avi")
    with pytest.raises(FileNotFoundError, match="checkpoints/last.pt"):
        evaluate.evaluate_run(tmp_path)
    with pytest.raises(SystemExit):  # argparse's usage error, with the message
        evaluate.main([str(tmp_path)])


def test_mp4_holds_every_frame_at_its_rate(tmp_path):
    imageio = pytest.importorskip("imageio.v2")
    pytest.importorskip("imageio_ffmpeg", reason="MP4 needs imageio's ffmpeg")
    frames = torch.randint(0, 256, (12, 32, 48, 3), dtype=torch.uint8).numpy()
    path = write_video(tmp_path / "policy.mp4", frames, fps=25)
    with imageio.get_reader(path) as reader:
        assert reader.count_frames() == 12
        assert reader.get_meta_data()["fps"] == pytest.approx(25)
        assert reader.get_data(0).shape == (32, 48, 3)


def test_mp4_without_ffmpeg_names_the_install(tmp_path, monkeypatch):
    imageio = pytest.importorskip("imageio.v2")

    def no_ffmpeg(*args, **kwargs):  # what imageio raises when its plugin is missing
        raise ImportError("No module named 'imageio_ffmpeg'")

    monkeypatch.setattr(imageio, "mimwrite", no_ffmpeg)
    frames = torch.zeros(3, 8, 8, 3, dtype=torch.uint8).numpy()
    with pytest.raises(ValueError, match=r"\.\[video\]"):
        write_video(tmp_path / "policy.mp4", frames, fps=25)
