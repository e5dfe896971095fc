"""TRL 1.20's ``GRPOConfig`` beside ours: the options grpo-lm does not implement, TRL's spellings of our values, the TRL
names that set ours, the ``generation_kwargs`` that generate may take, and the defaults that are not TRL's.

A TRL script passes the unimplemented options (:data:`UNIMPLEMENTED`) by habit. Given at TRL's default value, which changes
nothing in TRL, or at a value in :data:`SAME_HERE`, which describes what grpo-lm does anyway, such an option is
accepted and dropped. Any other value stops with a one-line :class:`ConfigError` that names it, so
no setting is ever silently ignored. The names and defaults were read off
``dataclasses.fields(trl.GRPOConfig)`` of trl 1.20.0; the options grpo-lm implements (see
:mod:`grpo_lm.config`) are left out. :func:`normalise_trl_values` and :func:`resolve_trl_names` run in every
``GRPOConfig``'s ``__post_init__``.
"""

from __future__ import annotations

import difflib
import typing
from typing import Any

from grpo_lm.errors import ConfigError

TRL_VERSION = "1.20.0"


UNIMPLEMENTED: dict[str, Any] = {
    'lr_scheduler_kwargs': None,
    'optim': 'adamw_torch_fused',
    'optim_args': None,
    'optim_target_modules': None,
    'average_tokens_across_devices': True,
    'label_smoothing_factor': 0.0,
    'fp16': False,
    'bf16_full_eval': False,
    'fp16_full_eval': False,
    'tf32': None,
    'activation_checkpointing_kwargs': None,
    'gradient_checkpointing_kwargs': None,
    'torch_compile': False,
    'torch_compile_backend': None,
    'torch_compile_mode': None,
    'use_liger_kernel': False,
    'liger_kernel_config': None,
    'use_cache': False,
    'neftune_noise_alpha': None,
    'torch_empty_cache_steps': None,
    'auto_find_batch_size': False,
    'logging_strategy': 'steps',
    'logging_first_step': False,
    'log_on_each_node': True,
    'logging_nan_inf_filter': True,
    'include_num_input_tokens_seen': 'no',
    'log_level': 'passive',
    'log_level_replica': 'warning',
    'disable_tqdm': None,
    'run_name': None,
    'project': 'huggingface',
    'trackio_space_id': None,
    'trackio_bucket_id': None,
    'trackio_static_space_id': None,
    'eval_delay': 0,
    'per_device_eval_batch_size': 8,
    'prediction_loss_only': False,
    'eval_on_start': False,
    'eval_do_concat_batches': True,
    'eval_use_gather_object': False,
    'eval_accumulation_steps': None,
    'include_for_metrics': [],
    'batch_eval_metrics': False,
    'save_only_model': False,
    'save_strategy': 'steps',
    'save_on_each_node': False,
    'enable_jit_checkpoint': False,
    'push_to_hub': False,
    'hub_token': None,
    'hub_private_repo': None,
    'hub_model_id': None,
    'hub_strategy': 'every_save',
    'hub_always_push': False,
    'hub_revision': None,
    'load_best_model_at_end': False,
    'metric_for_best_model': None,
    'greater_is_better': None,
    'ignore_data_skip': False,
    'restore_callback_states_from_checkpoint': False,
    'full_determinism': False,
    'data_seed': None,
    'accelerator_config': None,
    'parallelism_config': None,
    'dataloader_drop_last': False,
    'dataloader_num_workers': 0,
    'dataloader_pin_memory': True,
    'dataloader_persistent_workers': False,
    'dataloader_prefetch_factor': None,
    'dataloader_multiprocessing_context': None,
    'dataloader_in_order': True,
    'remove_unused_columns': False,
    'label_names': None,
    'train_sampling_strategy': 'random',
    'length_column_name': 'length',
    'ddp_find_unused_parameters': None,
    'ddp_bucket_cap_mb': None,
    'ddp_broadcast_buffers': None,
    'ddp_static_graph': None,
    'ddp_backend': None,
    'ddp_timeout': 1800,
    'fsdp_config': None,
    'deepspeed': None,
    'debug': '',
    'skip_memory_metrics': True,
    'do_train': False,
    'do_eval': False,
    'do_predict': False,
    'resume_from_checkpoint': None,
    'local_rank': -1,
    'router_aux_loss_coef': None,
    'disable_dropout': False,
    'cast_lm_head_to_fp32': False,
    'ds3_gather_for_generation': True,
    'shuffle_dataset': True,
    'pad_to_multiple_of': 'auto',
    'cache_implementation': None,
    'use_vllm': False,
    'vllm_mode': 'colocate',
    'vllm_model_impl': 'vllm',
    'vllm_enable_sleep_mode': False,
    'vllm_structured_outputs_regex': None,
    'vllm_server_base_url': None,
    'vllm_server_host': '0.0.0.0',
    'vllm_server_port': 8000,
    'vllm_server_timeout': 240.0,
    'vllm_group_port': 51216,
    'vllm_gpu_memory_utilization': 0.3,
    'vllm_max_model_length': None,
    'vllm_tensor_parallel_size': 1,
    'max_tool_calling_iterations': None,
    'vllm_importance_sampling_correction': True,
    'vllm_importance_sampling_mode': 'sequence_mask',
    'vllm_importance_sampling_clip_max': 3.0,
    'vllm_importance_sampling_clip_min': None,
    'log_multimodal': True,
    'log_unique_prompts': False,
    'log_completions_hub_repo': None,
    'use_transformers_continuous_batching': False,
    'transformers_continuous_batching_config': None,
    'use_transformers_paged': False,
    'vllm_importance_sampling_cap': None,
}
"""TRL option name -> its default in TRL."""


SAME_HERE: dict[str, tuple[Any, ...]] = {
    "gradient_checkpointing_kwargs": ({"use_reentrant": False},),  # gradient_checkpointing is always non-reentrant here
    "optim": ("adamw_torch",),  # AdamW's maths; the fused kernel only changes float rounding
}
"""Values of unimplemented TRL options, other than TRL's default, that describe what grpo-lm does anyway."""


UNIMPLEMENTED_VALUES: dict[str, tuple[str, ...]] = {
    "lr_scheduler_type": ("cosine_with_restarts", "polynomial", "inverse_sqrt", "reduce_lr_on_plateau", "cosine_with_min_lr",
                          "cosine_warmup_with_min_lr", "warmup_stable_decay", "greedy"),
}
"""Values of options grpo-lm implements that name a TRL variant it does not."""


def is_trl_default(name: str, value: Any) -> bool:
    """Whether ``name`` is a TRL option grpo-lm does not implement, given at TRL's default or at a value in
    :data:`SAME_HERE` (so leaving it out changes nothing).

    >>> is_trl_default("use_vllm", False), is_trl_default("use_vllm", True), is_trl_default("no_such_option", None)
    (True, False, False)
    >>> is_trl_default("gradient_checkpointing_kwargs", {"use_reentrant": False})
    True
    """
    if name not in UNIMPLEMENTED:
        return False
    return any(_same(value, v) for v in (UNIMPLEMENTED[name], *SAME_HERE.get(name, ())))


def _same(value: Any, expected: Any) -> bool:
    if isinstance(value, bool) or isinstance(expected, bool):
        return value is expected
    try:
        return bool(value == expected)
    except Exception:  # noqa: BLE001 - a value without a plain equality (a tensor, an object) is not TRL's default
        return False


TRL_DEFAULT_EXCEPTIONS: dict[str, str] = {
    "bf16": "TRL's None means bfloat16 autocast unless fp16 is set, even on a CPU (a TRL user there writes bf16=False); grpo-lm "
            "is a CPU-first project where bfloat16 autocast is slower and less exact, so it is off unless asked for",
    "gradient_checkpointing": "TRL's None turns activation checkpointing on; here it is off (False), since it costs a forward "
                              "pass per backward and sends the model off fast_decoder, and the models this project trains fit without it",
}
"""GRPOConfig options whose default is not TRL 1.20's, each with the reason (tests/test_trl_defaults.py allows only these)."""


def normalise_trl_values(cfg: Any) -> None:
    """TRL's spellings of values that mean ours: scale_rewards true/false, report_to as a list or "none"."""
    if isinstance(cfg.scale_rewards, bool):
        cfg.scale_rewards = "group" if cfg.scale_rewards else "none"
    if isinstance(cfg.report_to, (list, tuple)):
        trackers = [t for t in cfg.report_to if t != "none"]
        if len(trackers) > 1:
            raise ConfigError(f"report_to: one tracker at a time, got {', '.join(trackers)}")
        cfg.report_to = trackers[0] if trackers else "none"
    if cfg.report_to == "all":
        raise ConfigError("report_to: 'all' is not taken here; name one tracker: tensorboard, wandb or trackio")


def resolve_trl_names(cfg: Any) -> None:
    """Turn TRL's names into ours where they overlap: batch size, warm-up ratio, checkpointing; refuse the two given at odds."""
    if cfg.activation_checkpointing is not None:
        cfg.gradient_checkpointing = cfg.activation_checkpointing
    if cfg.warmup_ratio is not None:
        if not 0 <= cfg.warmup_ratio < 1:
            raise ConfigError(f"warmup_ratio: must be in [0, 1), got {cfg.warmup_ratio}")
        if cfg.warmup_steps not in (0, cfg.warmup_ratio):
            raise ConfigError("warmup_ratio: set warmup_ratio or warmup_steps, not both")
        cfg.warmup_steps = cfg.warmup_ratio
    if cfg.num_train_epochs is not None and cfg.num_train_epochs <= 0:
        raise ConfigError(f"num_train_epochs: must be > 0, got {cfg.num_train_epochs}")
    resolve_batch(cfg)


def resolve_batch(cfg: Any) -> None:
    """TRL's batch arithmetic into ours: a generation round samples generation_batch_size = per_device_train_batch_size x
    processes x steps_per_generation completions (steps_per_generation defaulting to gradient_accumulation_steps, or set by
    generation_batch_size), which is prompts_per_step x num_generations; given prompts_per_step alone, the batch size follows
    from it. Both fields are left resolved, as TRL leaves them; a second check (after the built-in preset) derives them again
    from the one the user gave, or from the defaults."""
    given = getattr(cfg, "_given", None)

    def named(name: str) -> bool:  # set by the user (null, as TRL's None, is not a value); a resolved value of a first check is not
        return getattr(cfg, name) is not None and (given is None or name in given)

    if named("generation_batch_size") and named("steps_per_generation"):
        raise ConfigError("generation_batch_size and steps_per_generation: set one of them (each sets the other, as in TRL)")
    world, accumulation, g = cfg.world_size, cfg.gradient_accumulation_steps, cfg.num_generations
    source = "generation_batch_size" if named("generation_batch_size") else "steps_per_generation"
    if source == "generation_batch_size":
        total, per_step = cfg.generation_batch_size, cfg.per_device_train_batch_size * world
        if total < 1 or per_step < 1 or total % per_step:
            raise ConfigError(f"generation_batch_size: {total} completions is not a multiple of per_device_train_batch_size "
                              f"({cfg.per_device_train_batch_size}) x {world} process(es); make it one")
        if total % g:
            raise ConfigError(f"generation_batch_size: {total} completions are not whole groups of num_generations ({g}); "
                              f"make it a multiple of {g}")
        steps = total // per_step
    else:
        steps = cfg.steps_per_generation if named("steps_per_generation") else accumulation
        if steps < 1:
            raise ConfigError(f"steps_per_generation: must be >= 1, got {steps}")
    if steps % accumulation:
        raise ConfigError(f"{source}: makes {steps} accumulation step(s) per generation round, not a multiple of "
                          f"gradient_accumulation_steps ({accumulation}), so an optimizer step would span two rounds; make it one")
    # What the message calls the round's accumulation steps: as before rounds existed, unless a round has several optimizer steps.
    round_steps = f"{accumulation} accumulation step(s)" if steps == accumulation else f"{steps} steps_per_generation"
    processes = world * steps
    if cfg.prompts_per_step is None or given is None or "per_device_train_batch_size" in given:
        # prompts per round = completions per process and accumulation step x processes x steps / G, as TRL's generation batch
        completions = cfg.per_device_train_batch_size * processes
        if cfg.per_device_train_batch_size < 1 or completions % g:
            raise ConfigError(f"per_device_train_batch_size: {cfg.per_device_train_batch_size} completions x {world} process(es) "
                              f"x {round_steps} is not a multiple of num_generations ({g}); make it one")
        prompts = completions // g
        if cfg.prompts_per_step not in (None, prompts) and (given is None or "prompts_per_step" in given):
            raise ConfigError(f"per_device_train_batch_size: it makes {prompts} prompts per step, but prompts_per_step is "
                              f"{cfg.prompts_per_step}; set one of them")
        cfg.prompts_per_step = prompts
    else:
        if source == "generation_batch_size" and cfg.generation_batch_size != cfg.prompts_per_step * g:
            raise ConfigError(f"generation_batch_size: {cfg.generation_batch_size} completions, but prompts_per_step {cfg.prompts_per_step} "
                              f"x num_generations {g} makes {cfg.prompts_per_step * g} per round; set one of them")
        if (cfg.prompts_per_step * g) % processes == 0:
            # prompts_per_step given, the batch size not: the batch size it makes, so that the config reads consistently
            cfg.per_device_train_batch_size = cfg.prompts_per_step * g // processes
    if steps != accumulation and cfg.prompts_per_step % steps:
        raise ConfigError(f"{source}: the round's {cfg.prompts_per_step} prompts do not split into {steps} accumulation steps of "
                          f"whole groups; make prompts_per_step a multiple of {steps}")
    cfg.steps_per_generation, cfg.generation_batch_size = steps, cfg.prompts_per_step * g


def take_trl_model_options(cfg: Any) -> None:
    """TRL's model options into ours: model_init_kwargs' dtype (a torch.dtype or its name), trust_remote_code and
    gguf_file into their fields (other keys refused), and use_cpu into device: cpu."""
    kwargs = dict(cfg.model_init_kwargs or {})
    for key in ("dtype", "torch_dtype"):
        if key in kwargs:
            name = str(kwargs.pop(key)).removeprefix("torch.")
            if name not in typing.get_args(typing.get_type_hints(type(cfg))["dtype"]):
                raise ConfigError(f"model_init_kwargs: {key} {name!r} is not taken here; give float32, bfloat16 or float16")
            cfg.dtype = name  # type: ignore[assignment]
    if "trust_remote_code" in kwargs:
        cfg.trust_remote_code = bool(kwargs.pop("trust_remote_code"))
    if "gguf_file" in kwargs:
        cfg.gguf_file = str(kwargs.pop("gguf_file"))
    if kwargs:
        raise ConfigError(f"model_init_kwargs: {', '.join(map(repr, kwargs))} not taken here (only dtype, trust_remote_code and "
                          "gguf_file); remove it")
    cfg.model_init_kwargs = {}  # taken: the values now live in their own fields
    if cfg.use_cpu:
        if cfg.device == "cuda":
            raise ConfigError("use_cpu: contradicts device: cuda; set one of them")
        cfg.device = "cpu"


GENERATE_OPTIONS: dict[str, str] = {"min_new_tokens": "min_completion_length", "temperature": "temperature", "top_p": "top_p",
                                    "top_k": "top_k", "min_p": "min_p", "repetition_penalty": "repetition_penalty"}
"""generation_kwargs keys that set an option of ours, where the command has it (TRL's generation_kwargs win over its fields)."""


ROLLOUT_VALUES: dict[str, Any] = {"do_sample": True, "num_beams": 1, "num_return_sequences": 1, "use_cache": True, "disable_compile": True,
                                  "return_dict_in_generate": False, "output_scores": False, "output_logits": False,
                                  "output_attentions": False, "output_hidden_states": False}
"""generate keywords that the rollout sets itself: accepted (and dropped) at the rollout's own value, refused at any other."""


_BEAMS = ("num_beams", "num_beam_groups", "diversity_penalty", "length_penalty", "early_stopping", "constraints", "force_words_ids", "low_memory")
_ASSISTED = ("assistant_confidence_threshold", "assistant_early_exit", "assistant_ensemble_weight", "assistant_lookbehind", "target_lookbehind",
             "num_assistant_tokens", "num_assistant_tokens_schedule", "prompt_lookup_num_tokens", "max_matching_ngram_size", "is_assistant",
             "speculation_type", "use_mtp")
_CACHE = ("use_cache", "cache_implementation", "cache_config", "max_cache_len", "compile_config", "disable_compile", "prefill_chunk_size",
          "continuous_batching_config")
REFUSED_GENERATE_KEYS: dict[str, str] = {
    **dict.fromkeys(("max_new_tokens", "max_length"), "max_completion_length sets the completions' length; set it instead"),
    "num_return_sequences": "num_generations sets the completions per prompt; set it instead",
    "do_sample": "training samples (and evaluation decodes greedily) whatever it says; remove it",
    **dict.fromkeys(("eos_token_id", "pad_token_id", "bos_token_id", "decoder_start_token_id"),
                    "the rollout sets it, and every EOS id of the model's generation_config ends a completion; set them there"),
    "stop_strings": "a completion ends at an EOS id, and its mask would run past a stop string; remove it",
    **dict.fromkeys(("return_dict_in_generate", "output_scores", "output_logits", "output_attentions", "output_hidden_states"),
                    "it changes what generate returns to the rollout; remove it"),
    **dict.fromkeys(_BEAMS, "beam search ranks sequences instead of sampling them; remove it"),
    **dict.fromkeys(("penalty_alpha", "dola_layers", "token_healing", "guidance_scale"), "a decoding method other than sampling; remove it"),
    **dict.fromkeys(_ASSISTED, "assisted (speculative) decoding is not implemented; remove it"),
    **dict.fromkeys(_CACHE, "the rollout manages generate's KV cache (a group's prompt is prefilled once); remove it"),
}
"""generate keywords that would break the rollout, each with the reason and the fix (``ROLLOUT_VALUES`` are let through at those values)."""


def take_generation_kwargs(cfg: Any) -> dict[str, Any]:
    """Check TRL's ``generation_kwargs`` and split them: the keys that name an option of ``cfg`` (:data:`GENERATE_OPTIONS`) are
    returned as ``{option: value}`` for the caller to coerce into those fields, and ``cfg.generation_kwargs`` keeps the rest,
    which :func:`grpo_lm.lm.generation.generate_keywords` passes to ``generate`` as they are.

    Refused in one line: a key that ``transformers.GenerationConfig`` does not know (with the nearest name), and one that
    would break the rollout (:data:`REFUSED_GENERATE_KEYS`), unless it is at the rollout's own value (:data:`ROLLOUT_VALUES`).
    """
    kwargs = dict(cfg.generation_kwargs or {})
    cfg.generation_kwargs = {}
    if not kwargs:
        return {}
    from transformers import GenerationConfig  # here: a second of import, paid only by a config that has generation_kwargs

    known = {k for k in vars(GenerationConfig()) if not k.startswith("_")} - {"transformers_version"}
    taken: dict[str, Any] = {}
    for key, value in kwargs.items():
        if key in GENERATE_OPTIONS and hasattr(cfg, GENERATE_OPTIONS[key]):
            taken[GENERATE_OPTIONS[key]] = value
        elif key in ROLLOUT_VALUES and _same(value, ROLLOUT_VALUES[key]):
            continue
        elif key in REFUSED_GENERATE_KEYS:
            raise ConfigError(f"generation_kwargs: {key}={value!r} is not taken here: {REFUSED_GENERATE_KEYS[key]}")
        elif key not in known:
            near = difflib.get_close_matches(key, sorted(known), n=1)
            raise ConfigError(f"generation_kwargs: {key!r} is not a generate() option{f' (did you mean {near[0]!r}?)' if near else ''}; remove it")
        else:
            cfg.generation_kwargs[key] = value
    return taken
