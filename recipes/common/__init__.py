"""The training harness both recipes share.

``recipes/vlearn/train.py`` and ``recipes/sac/train.py`` differ only in the loss module and
its optimisers; everything else lives here once, one module per concept:

- ``envs``: dm_control, Gymnasium MuJoCo and MyoSuite behind one ``env`` config;
- ``networks``: the actor, the critic and the observation norm;
- ``options``: checks of single config values (type and range) that name the option;
- ``data``: TorchRL's ``Collector``, the replay buffer, warm-up log-probs;
- ``loggers``: csv, W&B or TensorBoard through ``torchrl.record.loggers``;
- ``evaluation``: deterministic evaluation episodes;
- ``checkpoints``: atomic checkpoints, resumed with ``resume=<path>``;
- ``provenance``: package versions and git commit, ``versions.yaml`` in each run directory;
- ``trained``: a run's agent rebuilt from its last checkpoint, to evaluate or analyse it;
- ``video``: one evaluation episode rendered to a GIF or MP4;
- ``loop``: the training loop itself, which reads

      collect -> extend -> update -> log -> evaluate -> checkpoint

  with each block timed under ``timeit``.

Units: every data counter in the config (``total_frames``, ``frames_per_batch``,
``init_random_frames``, ``eval.every_frames``, ``checkpoint.every_frames``) counts *frames*,
i.e. simulator steps (SPEC §7). A policy step is ``env.action_repeat`` frames; one replay
transition is one policy step, and ``optim.utd_ratio`` is gradient steps per policy step.
"""

import ctypes.util
import os

# dm_control picks an OpenGL backend on import and warns through glfw when there is no
# display. Only videos render (recipes/evaluate.py), so headless machines get EGL when it
# exists, else no renderer.
# Set here, before any submodule can import dm_control.
if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl" if ctypes.util.find_library("EGL") else "disable"

from recipes.common.checkpoints import (
    CheckpointError,
    check_resume_config,
    last_checkpoint_path,
    load_checkpoint,
    load_run_checkpoint,
    save_checkpoint,
)  # noqa: E402
from recipes.common.data import (  # noqa: E402
    fill_warmup_log_prob,
    load_replay_buffer_state,
    make_collector,
    make_replay_buffer,
    replay_buffer_state,
)
from recipes.common.envs import make_environment  # noqa: E402
from recipes.common.evaluation import evaluate, evaluate_with_values  # noqa: E402
from recipes.common.loggers import make_logger  # noqa: E402
from recipes.common.loop import (  # noqa: E402
    Agent,
    OptimizerGroup,
    normalize_transitions,
    restore_checkpoint,
    train,
)
from recipes.common.networks import (  # noqa: E402
    make_actor,
    make_critic,
    make_observation_norm,
)
from recipes.common.options import (  # noqa: E402
    require_bool,
    require_count,
    require_polyak_rate,
    require_unit_interval,
)

__all__ = [
    "Agent",
    "CheckpointError",
    "check_resume_config",
    "OptimizerGroup",
    "evaluate",
    "evaluate_with_values",
    "fill_warmup_log_prob",
    "last_checkpoint_path",
    "load_checkpoint",
    "load_run_checkpoint",
    "load_replay_buffer_state",
    "make_actor",
    "make_collector",
    "make_critic",
    "make_environment",
    "make_logger",
    "make_observation_norm",
    "make_replay_buffer",
    "normalize_transitions",
    "replay_buffer_state",
    "require_bool",
    "require_count",
    "require_polyak_rate",
    "require_unit_interval",
    "restore_checkpoint",
    "save_checkpoint",
    "train",
]
