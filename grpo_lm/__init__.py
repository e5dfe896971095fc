"""grpo-lm: Group Relative Policy Optimization for causal LMs and classic control.

The Python API has TRL's shape::

    from grpo_lm import GRPOConfig, GRPOTrainer

    trainer = GRPOTrainer(model="path/or/hub-id", reward_funcs=[my_reward], args=GRPOConfig(output_dir="runs/x"),
                          train_dataset=dataset)
    summary = trainer.train()

``GRPOConfig`` and ``GRPOTrainer`` are imported on first use, so that importing a light module of
the package (``grpo_lm.outputs``, ``grpo_lm.errors``) does not load torch: the benchmarks' parent
processes rely on that to keep their children's memory figures their own.
"""

from __future__ import annotations

from typing import Any

from grpo_lm.errors import ConfigError

__all__ = ["ConfigError", "GRPOConfig", "GRPOTrainer"]


def __getattr__(name: str) -> Any:
    if name == "GRPOConfig":
        from grpo_lm.config import GRPOConfig

        return GRPOConfig
    if name == "GRPOTrainer":
        from grpo_lm.lm.trainer import GRPOTrainer

        return GRPOTrainer
    raise AttributeError(f"module 'grpo_lm' has no attribute {name!r}")
