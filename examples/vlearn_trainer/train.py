"""Vlearn through TorchRL's config-driven trainer: compose, instantiate, train.

python examples/vlearn_trainer/train.py collector.total_frames=100_000
"""

from __future__ import annotations

import hydra
import torch
from torchrl.trainers.algorithms.configs import instantiate_trainer

import torchrl_vlearn.trainers  # noqa: F401  (registers loss: vlearn, trainer: vlearn)


@hydra.main(config_path=".", config_name="config", version_base="1.3")
def main(cfg) -> None:
    # Subnormal floats make CPU matmuls slower as training goes on (docs/recipes.md,
    # flush_denormal); the recipes flush them too.
    torch.set_flush_denormal(True)
    trainer = instantiate_trainer(cfg)
    with trainer.stop_on_signal():
        trainer.train()


if __name__ == "__main__":
    main()
