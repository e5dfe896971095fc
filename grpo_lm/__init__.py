"""grpo-lm: Group Relative Policy Optimization for causal LMs and classic control.

The Python API has TRL's shape::

    from grpo_lm import GRPOConfig, GRPOTrainer

    trainer = GRPOTrainer(model="path/or/hub-id", reward_funcs=[my_reward], args=GRPOConfig(output_dir="runs/x"),
                          train_dataset=dataset)
    summary = trainer.train()

``GRPOTrainer`` is imported on first use, so that ``import grpo_lm`` (and the CLI's start) does not
pay for torch and transformers before it needs them.
"""

from __future__ import annotations

from typing import Any

from grpo_lm.config import GRPOConfig
from grpo_lm.errors import ConfigError

__all__ = ["ConfigError", "GRPOConfig", "GRPOTrainer"]


def __getattr__(name: str) -> Any:
    if name == "GRPOTrainer":
        from grpo_lm.lm.trainer import GRPOTrainer

        return GRPOTrainer
    raise AttributeError(f"module 'grpo_lm' has no attribute {name!r}")
