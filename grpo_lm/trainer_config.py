"""``grpo-lm train``'s options from transformers' ``TrainingArguments`` that are about the run rather than GRPO: the
optimizer and its schedule's arguments, checkpointing by strategy, the tool-call limit's TRL name, dropout, determinism,
the progress bar and the first logged step, and the tracker run's name. Names and defaults are TRL 1.20's;
:class:`grpo_lm.config.GRPOConfig` takes them from this base, and :func:`resolve_trainer_options` turns them into ours.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

from grpo_lm.errors import ConfigError

OPTIMIZERS = ("adamw_torch_fused", "adamw_torch", "adafactor", "sgd", "adagrad", "rmsprop")
"""``optim``'s values: transformers' names of the optimizers built here (:func:`grpo_lm.lm.update.build_optimizer`)."""


@dataclass
class TrainerConfig:
    """Trainer's run options."""

    # --- optimisation ---
    optim: str = "adamw_torch_fused"
    """The optimizer, by transformers' name: adamw_torch_fused (TRL's default; torch's fused AdamW, or its for-each kernel where fused does not apply, as under fsdp), adamw_torch, adafactor, sgd, adagrad or rmsprop. AdamW takes learning_rate, weight_decay and the adam_* options; the others learning_rate, weight_decay and optim_args."""
    optim_args: str | None = None
    """More keyword arguments for the optimizer, as transformers writes them: 'momentum=0.9,nesterov=True'."""
    lr_scheduler_kwargs: dict | None = None
    """More keyword arguments for lr_scheduler_type's schedule (transformers' get_scheduler), e.g. {'num_cycles': 0.5} for cosine."""

    # --- outputs, evaluation and logging ---
    save_strategy: Literal["steps", "no"] = "steps"
    """TRL's: steps saves a checkpoint every save_steps steps; no saves none, only the final model, whatever save_steps says."""
    max_tool_calling_iterations: int | None = None
    """TRL's name for the tool-call limit: N sets max_turns to N + 1 (each tool call costs one model turn, and the model answers in the last), whatever max_turns says. Null: max_turns."""
    disable_dropout: bool = False
    """TRL's: set every dropout module of the policy (and the reference) to p = 0, so that the sampled and trained log-probs agree."""
    full_determinism: bool = False
    """Trainer's: torch.use_deterministic_algorithms(True) as well as the seed, so that a run repeats exactly where a kernel would be nondeterministic (slower on a GPU)."""
    disable_tqdm: bool | None = None
    """True hides the progress bar; null or false draws it (on the main process)."""
    logging_first_step: bool = False
    """Trainer's: also write a metrics row after step 1, whatever logging_steps is."""
    run_name: str | None = None
    """The tracker's run name (report_to); null names it after output_dir."""
    metric_for_best_model: str | None = None
    """Trainer's: the held-out score that state.best_metric tracks from the first step's evaluation on, and transformers' EarlyStoppingCallback watches: accuracy, reward_mean or rewards/<fn>/mean (Trainer's eval_ prefix taken too)."""
    greater_is_better: bool | None = None
    """Whether a larger metric_for_best_model is better; null: true unless its name ends in loss, as Trainer."""
    log_completions: bool = False
    """TRL's console table: at each logging step also print num_completions_to_print completions with their rewards and advantages."""
    num_completions_to_print: int | None = None
    """Completions printed by log_completions; default all of the main process's batch."""


def parse_optim_args(text: str | None) -> dict[str, Any]:
    """transformers' ``optim_args`` string into keyword values: ``'momentum=0.9,nesterov=True'`` -> {'momentum': 0.9, 'nesterov': True}.

    >>> parse_optim_args("momentum=0.9, nesterov=True,dampening=0")
    {'momentum': 0.9, 'nesterov': True, 'dampening': 0}
    """
    out: dict[str, Any] = {}
    for part in filter(None, (p.strip() for p in (text or "").split(","))):
        key, eq, value = part.partition("=")
        if not eq or not key.strip():
            raise ConfigError(f"optim_args: expected key=value pairs separated by commas, got {part!r}")
        out[key.strip()] = _literal(value.strip())
    return out


def _literal(value: str) -> Any:
    if value in ("True", "true", "False", "false"):
        return value.lower() == "true"
    for kind in (int, float):
        try:
            return kind(value)
        except ValueError:
            pass
    return value


def resolve_trainer_options(cfg: Any) -> None:
    """Check the Trainer options and turn them into ours. As in TRL, save_strategy no saves nothing whatever save_steps says
    (save_steps becomes 0), and max_tool_calling_iterations N sets max_turns to N + 1."""
    if cfg.optim not in OPTIMIZERS:
        raise ConfigError(f"optim: {cfg.optim!r} is not built here; choose {', '.join(OPTIMIZERS)}")
    extra = parse_optim_args(cfg.optim_args)
    if cfg.optim.startswith("adamw") and extra:
        raise ConfigError(f"optim_args: AdamW takes adam_beta1, adam_beta2 and adam_epsilon; remove {', '.join(extra)}")
    if cfg.lr_scheduler_kwargs is not None and not isinstance(cfg.lr_scheduler_kwargs, dict):
        raise ConfigError(f"lr_scheduler_kwargs: expected a mapping of keyword arguments, got {cfg.lr_scheduler_kwargs!r}")
    if cfg.save_strategy == "no":
        cfg.save_steps = 0
    if cfg.max_tool_calling_iterations is not None:
        if cfg.max_tool_calling_iterations < 0:
            raise ConfigError(f"max_tool_calling_iterations: must be >= 0, got {cfg.max_tool_calling_iterations}")
        cfg.max_turns = cfg.max_tool_calling_iterations + 1
