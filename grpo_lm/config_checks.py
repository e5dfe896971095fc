"""The checks every config gets, wherever it was built (flags, YAML or Python): option names, field types, ranges and the
rules across fields. Each failure is one :class:`ConfigError` line that names the field and the fix."""

from __future__ import annotations

import functools
import typing
from dataclasses import MISSING, fields
from typing import Any

from grpo_lm.argparsing import coerce, unknown_option
from grpo_lm.errors import ConfigError
from grpo_lm.trl_options import changes_nothing

LORA_FIELDS = ("lora_r", "lora_alpha", "lora_dropout", "lora_target_modules", "merge_adapter_on_save")
"""GRPOConfig options that only mean something with use_peft; setting one without it is refused rather than ignored."""


def checked_options(cls: type) -> type:
    """Wrap a config dataclass's ``__init__``: options by keyword only; a TRL-only option at TRL's default is dropped, and
    any other unknown name (or a TRL-only option set to something else) raises :func:`unknown_option`'s ConfigError.
    The names passed are kept as ``_given`` (not a field), for the built-in preset."""
    init = cls.__init__
    names = [f.name for f in fields(cls) if f.init]

    @functools.wraps(init)
    def __init__(self: Any, *args: Any, **kwargs: Any) -> None:
        if args:
            raise ConfigError(f"{cls.__name__}: give options by name, e.g. {cls.__name__}(output_dir='runs/x')")
        for key in [k for k in kwargs if k not in names]:
            if changes_nothing(key, kwargs[key]):
                del kwargs[key]
            else:
                raise unknown_option(key, names, cls.__name__)
        # The options passed by name: the built-in task's preset (GRPOConfig.apply_presets) fills in only the others.
        object.__setattr__(self, "_given", frozenset(kwargs))
        init(self, **kwargs)

    cls.__init__ = __init__  # type: ignore[method-assign]
    return cls


def check_field_types(cfg: Any) -> None:
    """Coerce every field to its annotated type, as YAML and flags are, so a config built in Python gets the same one-line errors."""
    hints = typing.get_type_hints(type(cfg))
    for f in fields(cfg):
        setattr(cfg, f.name, coerce(f.name, getattr(cfg, f.name), hints[f.name]))


def check_batch_shape(cfg: Any) -> None:
    """The group size and the accumulation steps, which the TRL batch-size mapping divides by: checked before it runs."""
    if cfg.gradient_accumulation_steps < 1:
        raise ConfigError(f"gradient_accumulation_steps: must be >= 1, got {cfg.gradient_accumulation_steps}")
    if cfg.num_generations < 2:
        raise ConfigError(f"num_generations: a group needs at least 2 completions, got {cfg.num_generations}")


def check_grpo_options(cfg: Any) -> None:
    """GRPOConfig's ranges and cross-field rules, after its fields have their types and TRL's names are resolved."""
    for name in ("prompts_per_step", "num_iterations", "max_nonfinite_steps", "logging_steps"):
        if getattr(cfg, name) < 1:
            raise ConfigError(f"{name}: must be >= 1, got {getattr(cfg, name)}")
    for name in ("max_completions", "eval_steps", "save_steps", "log_completions_steps", "warmup_steps", "micro_batch_size",
                 "save_total_limit", "num_completions_to_log"):
        if getattr(cfg, name) is not None and getattr(cfg, name) < 0:
            raise ConfigError(f"{name}: must be >= 0, got {getattr(cfg, name)}")
    if cfg.max_turns < 1:
        raise ConfigError(f"max_turns: must be >= 1 (model turns per episode), got {cfg.max_turns}")
    if cfg.max_transcript_length < 1:
        raise ConfigError(f"max_transcript_length: must be >= 1, got {cfg.max_transcript_length}")
    if not cfg.tool_timeout > 0:
        raise ConfigError(f"tool_timeout: must be > 0 seconds, got {cfg.tool_timeout}")
    if cfg.eval_steps is not None and cfg.eval_steps >= 1 and not float(cfg.eval_steps).is_integer():
        raise ConfigError(f"eval_steps: a count of steps (>= 1) must be whole, or a fraction in (0, 1); got {cfg.eval_steps}")
    if cfg.max_steps < 1 and cfg.max_steps != -1:
        raise ConfigError(f"max_steps: must be >= 1, or -1 to train for num_train_epochs; got {cfg.max_steps}")
    if cfg.warmup_steps >= 1 and not float(cfg.warmup_steps).is_integer():
        raise ConfigError(f"warmup_steps: a count of updates (>= 1) must be whole, or a fraction in (0, 1); got {cfg.warmup_steps}")
    for name in ("adam_beta1", "adam_beta2"):
        if not 0 <= getattr(cfg, name) < 1:
            raise ConfigError(f"{name}: must be in [0, 1), got {getattr(cfg, name)}")
    if cfg.adam_epsilon <= 0:
        raise ConfigError(f"adam_epsilon: must be > 0, got {cfg.adam_epsilon}")
    if cfg.num_completions_to_print is not None and cfg.num_completions_to_print < 1:
        raise ConfigError(f"num_completions_to_print: must be >= 1 or null (all), got {cfg.num_completions_to_print}")
    if cfg.learning_rate <= 0:
        raise ConfigError(f"learning_rate: must be > 0, got {cfg.learning_rate}")
    if cfg.epsilon <= 0:
        raise ConfigError(f"epsilon: must be > 0, got {cfg.epsilon}")
    if cfg.epsilon_high is not None and cfg.epsilon_high <= 0:
        raise ConfigError(f"epsilon_high: must be > 0 or null, got {cfg.epsilon_high}")
    if cfg.beta < 0:
        raise ConfigError(f"beta: must be >= 0, got {cfg.beta}")
    if cfg.max_grad_norm < 0:
        raise ConfigError(f"max_grad_norm: must be >= 0, got {cfg.max_grad_norm}")
    if cfg.loss_type == "reg_grpo" and cfg.importance_sampling_level != "token":
        raise ConfigError("importance_sampling_level: sequence is GSPO's clipped ratio; reg_grpo has no clip, so leave it at token")
    if cfg.loss_type == "reg_grpo" and cfg.micro_batch_size % cfg.num_generations:
        raise ConfigError(f"micro_batch_size: reg_grpo standardises within groups, so it must be a multiple of num_generations "
                          f"({cfg.num_generations})")
    if cfg.baseline != "group_mean" and cfg.scale_rewards == "group":
        raise ConfigError(f"baseline: '{cfg.baseline}' does not centre each group, so a group's std may be 0; set scale_rewards to batch or none")
    if cfg.baseline != "group_mean" and cfg.corpo_threshold is not None:
        raise ConfigError("corpo_threshold: CoRPO defines its own baseline; leave baseline at group_mean")
    if cfg.multi_objective_aggregation == "normalize_then_sum" and (cfg.baseline != "group_mean" or cfg.corpo_threshold is not None
                                                                    or cfg.scale_rewards != "group"):
        raise ConfigError("multi_objective_aggregation: normalize_then_sum standardises each function in its group and the sum over "
                          "the batch; leave scale_rewards at group, baseline at group_mean and corpo_threshold unset")
    if not 0 < cfg.baseline_ema_decay < 1:
        raise ConfigError(f"baseline_ema_decay: must be in (0, 1), got {cfg.baseline_ema_decay}")
    if cfg.max_dynamic_sampling_rounds < 0:
        raise ConfigError(f"max_dynamic_sampling_rounds: must be >= 0, got {cfg.max_dynamic_sampling_rounds}")
    if cfg.corpo_threshold is not None and cfg.scale_rewards != "none":
        raise ConfigError("corpo_threshold: CoRPO's advantage is R - max(group mean, threshold), unscaled; also set scale_rewards: none")
    if cfg.logprob_chunk_size is not None and cfg.logprob_chunk_size < 0:
        raise ConfigError(f"logprob_chunk_size: must be >= 0 (0 = unchunked) or null (automatic), got {cfg.logprob_chunk_size}")
    if cfg.lora_r < 1:
        raise ConfigError(f"lora_r: must be >= 1, got {cfg.lora_r}")
    if cfg.lora_alpha <= 0:
        raise ConfigError(f"lora_alpha: must be > 0, got {cfg.lora_alpha}")
    if not 0 <= cfg.lora_dropout < 1:
        raise ConfigError(f"lora_dropout: must be in [0, 1), got {cfg.lora_dropout}")
    if not cfg.use_peft:
        for f in (f for f in fields(cfg) if f.name in LORA_FIELDS):
            default = f.default_factory() if f.default is MISSING else f.default  # type: ignore[misc]
            if getattr(cfg, f.name) != default:
                raise ConfigError(f"{f.name}: applies only to a LoRA run; also set use_peft: true, or leave {f.name} out")
    if cfg.prompts_per_step % cfg.gradient_accumulation_steps:
        raise ConfigError(f"gradient_accumulation_steps: must divide prompts_per_step ({cfg.prompts_per_step}), "
                          f"got {cfg.gradient_accumulation_steps}")
    if cfg.dynamic_sampling and cfg.gradient_accumulation_steps > 1:
        raise ConfigError("dynamic_sampling: refills the whole batch in rounds, so it needs gradient_accumulation_steps: 1")
    if cfg.dynamic_sampling and cfg.parts_per_round > 1:
        raise ConfigError("dynamic_sampling: may keep fewer groups than a round holds, which would not split into "
                          f"{cfg.parts_per_round} optimizer steps; leave steps_per_generation and generation_batch_size out")
    if cfg.num_generations_eval is not None and cfg.num_generations_eval < 1:
        raise ConfigError(f"num_generations_eval: must be >= 1 or null (no sampled evaluation), got {cfg.num_generations_eval}")
    if cfg.resume and cfg.overwrite:
        raise ConfigError("resume and overwrite: choose one")
    check_fsdp(cfg)
    check_objective_options(cfg)


def check_objective_options(cfg: Any) -> None:
    """The objective variants' ranges and rules (:mod:`grpo_lm.objective_config`); cispo's null epsilon_high is TRL's 5.0."""
    if cfg.loss_type == "cispo" and cfg.epsilon_high is None:
        cfg.epsilon_high = 5.0
    if cfg.delta is not None:
        if cfg.loss_type not in ("grpo", "dapo", "dr_grpo", "bnpo", "luspo"):
            raise ConfigError(f"delta: two-sided clipping applies to the clipped surrogate (grpo, dapo, dr_grpo, bnpo, luspo), not "
                              f"{cfg.loss_type}; leave it out")
        high = cfg.epsilon if cfg.epsilon_high is None else cfg.epsilon_high
        if not cfg.delta > 1 + high:
            raise ConfigError(f"delta: must be > 1 + epsilon_high ({1 + high:g}), got {cfg.delta}")
    for name in ("sapo_temperature_neg", "sapo_temperature_pos", "vespo_lambda_pos", "vespo_lambda_neg"):
        if not getattr(cfg, name) > 0:
            raise ConfigError(f"{name}: must be > 0, got {getattr(cfg, name)}")
    for name in ("vespo_k_pos", "vespo_k_neg", "entropy_coef_min", "entropy_coef_delta", "off_policy_mask_threshold"):
        if getattr(cfg, name) is not None and getattr(cfg, name) < 0:
            raise ConfigError(f"{name}: must be >= 0, got {getattr(cfg, name)}")
    if not 0 < cfg.top_entropy_quantile <= 1:
        raise ConfigError(f"top_entropy_quantile: must be in (0, 1], got {cfg.top_entropy_quantile}")
    if cfg.loss_type == "reg_grpo" and (cfg.top_entropy_quantile < 1 or cfg.off_policy_mask_threshold is not None):
        raise ConfigError("loss_type: reg_grpo is a per-sequence regression with no per-token policy term to mask; leave "
                          "top_entropy_quantile and off_policy_mask_threshold out")
    if cfg.entropy_coef_min > cfg.entropy_coef_max:
        raise ConfigError(f"entropy_coef_min: {cfg.entropy_coef_min} is above entropy_coef_max ({cfg.entropy_coef_max}); lower it")
    if cfg.use_adaptive_entropy and not cfg.entropy_coef_min <= cfg.entropy_coef <= cfg.entropy_coef_max:
        raise ConfigError(f"entropy_coef: the adaptive coefficient starts in [entropy_coef_min, entropy_coef_max], got {cfg.entropy_coef}")
    if not 0 <= cfg.ref_model_mixup_alpha <= 1:
        raise ConfigError(f"ref_model_mixup_alpha: must be in [0, 1], got {cfg.ref_model_mixup_alpha}")
    if cfg.ref_model_sync_steps < 1:
        raise ConfigError(f"ref_model_sync_steps: must be >= 1, got {cfg.ref_model_sync_steps}")
    if cfg.sync_ref_model:
        if cfg.beta == 0:
            raise ConfigError("sync_ref_model: beta is 0, so there is no reference to sync; set beta > 0 or leave sync_ref_model out")
        if cfg.use_peft:
            raise ConfigError("sync_ref_model: under use_peft the reference is the adapter switched off, not a model to mix into "
                              "(TRL refuses it too); leave sync_ref_model out")
        if cfg.fsdp:
            raise ConfigError("sync_ref_model: not implemented under fsdp (the sharded reference would need its own checkpoint); "
                              "leave one of them out")


def check_fsdp(cfg: Any) -> None:
    """fsdp: TRL's space-separated options, of which FSDP2 here takes full_shard or shard_grad_op (and auto_wrap)."""
    words = (cfg.fsdp or "").split()
    if not words:
        return
    modes = [w for w in words if w in ("full_shard", "shard_grad_op")]
    other = [w for w in words if w not in ("full_shard", "shard_grad_op", "auto_wrap")]
    if other or len(modes) != 1:
        raise ConfigError(f"fsdp: {cfg.fsdp!r}; give full_shard or shard_grad_op (optionally with auto_wrap): offload and hybrid "
                          "sharding are not implemented")


def check_model_options(cfg: Any) -> None:
    """The model options' ranges: seed and the built-in model's warm start."""
    if not 0 <= cfg.seed < 2**32:
        raise ConfigError(f"seed: must be in [0, 2**32 - 1] (NumPy's seed range), got {cfg.seed}")
    if cfg.warmstart_max_steps < 1:
        raise ConfigError(f"warmstart_max_steps: must be >= 1, got {cfg.warmstart_max_steps}")
    if not cfg.warmstart_learning_rate > 0:
        raise ConfigError(f"warmstart_learning_rate: must be > 0, got {cfg.warmstart_learning_rate}")
    if not 0 < cfg.warmstart_target_accuracy <= 1:
        raise ConfigError(f"warmstart_target_accuracy: must be in (0, 1], got {cfg.warmstart_target_accuracy}")


def check_task_options(cfg: Any) -> None:
    """The lengths and the held-out fraction."""
    for name in ("max_completion_length", "max_prompt_length"):
        if getattr(cfg, name) is not None and getattr(cfg, name) < 1:
            raise ConfigError(f"{name}: must be >= 1, got {getattr(cfg, name)}")
    if cfg.min_completion_length < 0:
        raise ConfigError(f"min_completion_length: must be >= 0, got {cfg.min_completion_length}")
    if cfg.min_completion_length > cfg.max_completion_length:
        raise ConfigError(f"min_completion_length: {cfg.min_completion_length} is more than max_completion_length "
                          f"({cfg.max_completion_length}); lower it")
    if not 0 < cfg.eval_fraction < 1:
        raise ConfigError(f"eval_fraction: must be in (0, 1), got {cfg.eval_fraction}")


def check_reward_options(cfg: Any) -> None:
    """num_eval_prompts (where the command has it), reward_timeout and one weight per reward function."""
    if getattr(cfg, "num_eval_prompts", None) is not None and cfg.num_eval_prompts < 1:  # type: ignore[attr-defined]
        raise ConfigError(f"num_eval_prompts: must be >= 1, got {cfg.num_eval_prompts}")  # type: ignore[attr-defined]
    if not cfg.reward_timeout >= 0:
        raise ConfigError(f"reward_timeout: must be >= 0 seconds (0 waits forever), got {cfg.reward_timeout}")
    if cfg.reward_weights is not None and cfg.reward_funcs and len(cfg.reward_weights) != len(cfg.reward_funcs):
        raise ConfigError(
            f"reward_weights: {len(cfg.reward_weights)} weights for {len(cfg.reward_funcs)} reward_funcs; give one per function"
        )


def check_sampling_options(cfg: Any) -> None:
    """temperature, top_p, top_k, min_p and repetition_penalty."""
    if cfg.temperature <= 0:
        raise ConfigError(f"temperature: must be > 0 (use greedy decoding instead), got {cfg.temperature}")
    if not 0 < cfg.top_p <= 1:
        raise ConfigError(f"top_p: must be in (0, 1], got {cfg.top_p}")
    if cfg.top_k < 0:
        raise ConfigError(f"top_k: must be >= 0, got {cfg.top_k}")
    if cfg.min_p is not None and not 0 <= cfg.min_p <= 1:
        raise ConfigError(f"min_p: must be in [0, 1] (or null for none), got {cfg.min_p}")
    if cfg.repetition_penalty <= 0:
        raise ConfigError(f"repetition_penalty: must be > 0 (1.0 is none), got {cfg.repetition_penalty}")
