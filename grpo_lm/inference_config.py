"""The options of the commands that only run a model, ``grpo-lm eval`` and ``grpo-lm generate``: each combines the base
configs of :mod:`grpo_lm.config` that it reads, so its ``--help`` lists only those."""

from __future__ import annotations

from dataclasses import dataclass, field

from grpo_lm.config import DEFAULT_NUM_EVAL_PROMPTS, ModelConfig, RewardConfig, SamplingConfig, TaskConfig
from grpo_lm.config_checks import check_field_types, checked_options
from grpo_lm.errors import ConfigError


@checked_options
@dataclass
class EvalConfig(RewardConfig, TaskConfig, ModelConfig):
    """Options of ``grpo-lm eval``: greedy accuracy of a model on a task's held-out split."""

    # --- output ---
    num_eval_prompts: int = DEFAULT_NUM_EVAL_PROMPTS
    """Held-out prompts scored, greedily (the first N of the held-out split)."""
    output_json: str | None = None
    """Also write the results to this JSON file."""

    def __post_init__(self) -> None:
        check_field_types(self)
        ModelConfig.__post_init__(self)
        TaskConfig.__post_init__(self)
        RewardConfig.__post_init__(self)


@checked_options
@dataclass
class GenerateConfig(SamplingConfig, TaskConfig, ModelConfig):
    """Options of ``grpo-lm generate``: print completions for some prompts."""

    # --- prompts and decoding ---
    prompts: list[str] = field(default_factory=list)
    """Prompts to complete (comma-separated on the command line); empty takes the first num_prompts held-out prompts of the task."""
    num_prompts: int = 5
    """Held-out prompts to show when no prompts are given."""
    num_samples: int = 1
    """Completions per prompt; with greedy decoding they would all be equal, so above 1 they are sampled."""
    greedy: bool = True
    """Greedy decoding; false samples with temperature, top_p and top_k."""

    def __post_init__(self) -> None:
        check_field_types(self)
        ModelConfig.__post_init__(self)
        TaskConfig.__post_init__(self)
        SamplingConfig.__post_init__(self)
        if self.num_samples < 1 or self.num_prompts < 1:
            raise ConfigError("num_samples and num_prompts: must be >= 1")
