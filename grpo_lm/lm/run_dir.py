"""The LM run's directory: its default name, the config it records, what marks it as holding a run, how the refusals name
the resume and overwrite options, and the checkpoint a run resumes from (the newest that reads, or Trainer's
``resume_from_checkpoint`` path).

A directory that holds a run (:data:`RUN_MARKERS` or a checkpoint) is refused unless the run resumes it or overwrites it, as
:func:`grpo_lm.checkpoints.check_run_dir` says; transformers' Trainer writes into it instead, which here would mix two runs'
metrics and checkpoints. The Python API's messages name ``GRPOConfig(resume=True)``, ``train(resume_from_checkpoint=True)`` and
``GRPOConfig(overwrite=True)`` (:data:`PYTHON_NAMES`); the CLI's name its flags.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from datetime import datetime
from pathlib import Path
from typing import Any

from accelerate import PartialState

from grpo_lm.checkpoints import given_checkpoint, load_model_weights, resume_checkpoint
from grpo_lm.config import GRPOConfig
from grpo_lm.lm import distributed as dist
from grpo_lm.lm import fsdp
from grpo_lm.lm.models import load_adapter_weights
from grpo_lm.trackers import TRACKER_DIRS

RUN_MARKERS = ("metrics.jsonl", "summary.json", "final")
"""What marks a directory as holding a run, beside its checkpoints."""
OWN_FILES = (*RUN_MARKERS, "completions.jsonl", "training_curves.png", *TRACKER_DIRS)
"""What overwrite deletes, with the checkpoints: the run's own files, and nothing else of the directory."""
PYTHON_NAMES = {"resume": "GRPOConfig(resume=True) or train(resume_from_checkpoint=True)", "overwrite": "GRPOConfig(overwrite=True)"}
"""How the Python API's messages name the resume and overwrite options (``GRPOTrainer.option_names``)."""


def run_name(cfg: GRPOConfig, builtin_data: bool, reward_names: Sequence[str], env_name: str | None) -> str:
    """The default output directory's name: the built-in task's, else the data's and the rewards' (or the environment's)."""
    if builtin_data:
        return cfg.task
    data = Path(cfg.dataset_name).stem if cfg.dataset_name else "train_dataset"
    scored = "+".join(reward_names) or (env_name or "")
    name = f"{data}-{scored}" if scored else data
    return "".join(c if c.isalnum() or c in "+-_." else "_" for c in name)[:80]


def run_config(cfg: GRPOConfig, reward_specs: list[Any], builtin_data: bool) -> dict[str, Any]:
    """The config as summary.json and the tracker record it: the reward functions that ran (``reward_specs``), and no built-in
    task where the data came from elsewhere (summary.json's ``data`` names it then)."""
    return {**dataclasses.asdict(cfg), "reward_funcs": reward_specs, "task": cfg.task if builtin_data else None}


def output_dir(cfg: GRPOConfig, name: Callable[[], str]) -> Path:
    """``cfg.output_dir``, by default runs/<name>-<date>-<time>, the same on every process (their clocks may differ by a second)."""
    if cfg.output_dir is None:
        cfg.output_dir = str(Path("runs") / f"{name()}-{datetime.now():%Y%m%d-%H%M%S}")
    out = Path(dist.from_main_process(PartialState(), cfg.output_dir))
    cfg.output_dir = str(out)
    return out


def resume_point(out: Path, resume: bool | str | Path, model: Any, *, sharded: bool, use_peft: bool, log: Callable[[str], Any],
                 names: dict[str, str]) -> tuple[Path, dict[str, Any]]:
    """The checkpoint to resume from and its trainer state: the newest in ``out`` that reads in full (True), or the one given.
    Its weights are then ``model``'s (the adapter's under LoRA); a sharded run's are its DCP shards, which load with the
    optimizer once the model is sharded (the trainer's _restore)."""
    def load_weights(checkpoint: Path) -> None:
        fsdp.check_checkpoint_kind(checkpoint, sharded)
        if not sharded:
            load_model_weights(model, checkpoint / "model", load_adapter_weights if use_peft else None)

    return resume_checkpoint(out, load_weights, log, names) if resume is True else given_checkpoint(out, resume, load_weights)


def nothing_to_do(cfg: GRPOConfig, checkpoint: Path, step: int, completions_sampled: int) -> str:
    """The line for a run resumed from the end of it: max_steps reached, or the max_completions budget spent."""
    spent = 0 < cfg.max_completions <= completions_sampled
    where = f"{completions_sampled} completions, max_completions {cfg.max_completions}" if spent else f"step {step}, max_steps {cfg.max_steps}"
    return f"Nothing to do: {checkpoint} is the end of the run ({where}); raise max_steps or max_completions to train it further"
