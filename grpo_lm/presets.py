"""The built-in tasks' preset: the values they were tuned with, and the rule by which they apply.

The built-in tasks (``task``, used when neither ``dataset_name`` nor the API's ``train_dataset`` gives
the data) keep the values the project's figures were measured with, where the defaults are TRL's:
:data:`BUILTIN_PRESET` for every task, then the task's own :data:`TASK_SETTINGS`. They apply to every
option the user did not set, in the same order on both paths:

    dataclass defaults (TRL's)  <  the built-in task's preset  <  YAML  <  flags / keyword arguments

- the command line and YAML files: :func:`grpo_lm.argparsing.resolve` asks ``TaskConfig.presets``,
  which is :func:`task_presets`;
- Python: ``GRPOConfig(...)`` itself holds TRL's defaults (the data is not known yet); it remembers
  which options were passed by name, and :class:`grpo_lm.GRPOTrainer` applies the preset to the
  others (``GRPOConfig.apply_presets``, :func:`apply_task_presets`) when the data is a built-in task, never with
  ``train_dataset`` or ``dataset_name``. A preset value is also skipped where the user gave the TRL
  option it would contradict (:data:`PRESET_ALIASES`).

So ``grpo-lm train`` with no arguments, ``GRPOTrainer().train()`` and ``configs/addition.yaml`` are
the same toy run, while ``GRPOTrainer(model, rewards, args=GRPOConfig(...), train_dataset=ds)``
trains with TRL's defaults. This module is plain data: the tasks themselves are :mod:`grpo_lm.lm.tasks`.
"""

from __future__ import annotations

import typing
from typing import Any

from grpo_lm.argparsing import coerce

BUILTIN_PRESET: tuple[tuple[str, Any], ...] = (
    ("learning_rate", 1e-4), ("lr_scheduler_type", "constant_with_warmup"), ("warmup_steps", 10), ("loss_type", "grpo"),
    ("max_completion_length", 8), ("prompts_per_step", 16), ("max_steps", 800), ("seed", 0),
    ("eval_strategy", "steps"), ("eval_steps", 100), ("logging_steps", 1), ("save_steps", 200), ("save_total_limit", 2),
    ("use_bias_correction_kl", False), ("unbiased_std", False), ("min_completion_length", 1),
)
"""What every built-in task trains with unless the user sets it (before its own :data:`TASK_SETTINGS`). Held-out evaluation
is cheap here (500 prompts of 8 tokens on a 1M-parameter model), so it is on, every 100 steps; the KL recipes (reversal,
guess_number) were tuned without TRL's bias-corrected KL, and every task with the overview's population std and no
completion that is EOS alone."""


TASK_SETTINGS: dict[str, tuple[tuple[str, Any], ...]] = {
    "addition": (),
    "addition_chat": (),
    "reversal": (),
    "sorting": (),
    # format_regex's own default asks for <answer> tags; this task asks for the bare number.
    "sums_chat": (("reward_kwargs", {"format_regex": {"pattern": r"\s*-?\d+\s*", "full_match": True}}), ("max_completion_length", 16)),
    # 100 steps: a step scores its 128 completions in sandboxed processes (70 distinct ones a second on 2 cores) and took
    # 1.3 s, so 800 would take some 17 minutes; the first run, warm start included, took 173 s.
    "code": (("max_steps", 100),),
    # 100 steps, as configs/tool_addition.yaml: a step plays 128 episodes of up to 3 turns, so 800 would take ~20 minutes.
    # Warm start at 3e-4: at 1e-3 it had not reached its target after 610 steps (4.6 min); 3e-4 did at step 260.
    "tool_addition": (("max_turns", 3), ("max_completion_length", 32), ("max_transcript_length", 96), ("max_steps", 100),
                      ("warmstart_learning_rate", 3e-4)),
    # A warm start that keeps its guesses inside the range, and a KL term: without them the entropy and the solved rate
    # collapsed within 200 steps (docs/environments.md). 100 steps keep a first run within 5 minutes (200,
    # configs/guess_number.yaml's, took 427 s on 2 cores).
    "guess_number": (("max_turns", 6), ("max_completion_length", 4), ("max_transcript_length", 72),
                     ("warmstart_target_accuracy", 0.45), ("beta", 0.04), ("max_steps", 100)),
}
"""Options a built-in task needs beyond :data:`BUILTIN_PRESET` (the preset's max_completion_length of 8 cannot hold a tool
call; guess_number needs a KL term), as ``(name, value)`` pairs. Every built-in task has an entry."""


PRESET_ALIASES: dict[str, tuple[str, ...]] = {
    "prompts_per_step": ("per_device_train_batch_size", "generation_batch_size"),
    "max_steps": ("num_train_epochs",),
    "warmup_steps": ("warmup_ratio",),
}
"""A preset value for the key is skipped where the user gave one of these TRL options, which would contradict it."""


def task_presets(values: dict[str, Any], default_task: str) -> dict[str, Any]:
    """The built-in task's preset for the options not in ``values`` (those the user gave). None with ``dataset_name`` or an
    unknown task (refused later); a key whose TRL alias was given is left out."""
    settings = TASK_SETTINGS.get(values.get("task", default_task))
    if settings is None or values.get("dataset_name"):
        return {}
    preset = {**dict(BUILTIN_PRESET), **dict(settings)}
    return {k: v for k, v in preset.items() if k not in values and not any(alias in values for alias in PRESET_ALIASES.get(k, ()))}


def apply_task_presets(cfg: Any) -> None:
    """Give every option of ``cfg`` (a ``GRPOConfig``) not passed by name its built-in task preset value, then run its checks
    again. An option set on the object after it was built (``cfg.max_steps = 10``) counts as given too."""
    given = getattr(cfg, "_given", None)
    if given is None:  # not built through __init__ (copy.copy and the like keep _given): every value counts as given
        return
    hints = typing.get_type_hints(type(cfg))
    resolved = getattr(cfg, "_resolved", {})
    given = given | {name for name, value in resolved.items() if getattr(cfg, name) != value}
    preset = cfg.presets({name: getattr(cfg, name) for name in given})
    for key, value in preset.items():
        if key in hints:
            setattr(cfg, key, coerce(key, value, hints[key]))
    object.__setattr__(cfg, "_given", frozenset(given))
    cfg.__post_init__()
