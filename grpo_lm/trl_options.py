"""TRL 1.20's ``GRPOConfig`` beside ours: the options grpo-lm does not implement, TRL's spellings of our values, the TRL
names that set ours, and the defaults that are not TRL's (``generation_kwargs``: :mod:`grpo_lm.generation_kwargs`).

A TRL script passes the unimplemented options (:data:`UNIMPLEMENTED`) by habit. Each has its reason: it needs what
grpo-lm does not have (:data:`CANNOT_RUN_HERE`: vLLM, Liger, DeepSpeed, the hub, CUDA-only modes), it is not built
(:data:`NOT_IMPLEMENTED`), or it changes nothing here (:data:`NO_EFFECT`, accepted at any value). The first two are
accepted and dropped at TRL's default value, which changes nothing in TRL, or at a value in :data:`SAME_HERE`, which
describes what grpo-lm does anyway; any other value stops with a one-line :class:`ConfigError` that names the option and
its reason, so no setting is ever silently ignored. The names and defaults were read off
``dataclasses.fields(trl.GRPOConfig)`` of trl 1.20.0; the options grpo-lm implements (see
:mod:`grpo_lm.config`) are left out. :func:`normalise_trl_values` and :func:`resolve_trl_names` run in every
``GRPOConfig``'s ``__post_init__``.
"""

from __future__ import annotations

import typing
from typing import Any

from grpo_lm.errors import ConfigError

TRL_VERSION = "1.20.0"


UNIMPLEMENTED: dict[str, Any] = {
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
    'log_on_each_node': True,
    'logging_nan_inf_filter': True,
    'include_num_input_tokens_seen': 'no',
    'log_level': 'passive',
    'log_level_replica': 'warning',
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
    'ignore_data_skip': False,
    'restore_callback_states_from_checkpoint': False,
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


def _each(names: str, reason: str) -> dict[str, str]:
    return dict.fromkeys(names.split(), reason)


CANNOT_RUN_HERE: dict[str, str] = {
    **_each("use_vllm vllm_mode vllm_model_impl vllm_enable_sleep_mode vllm_structured_outputs_regex vllm_server_base_url "
            "vllm_server_host vllm_server_port vllm_server_timeout vllm_group_port vllm_gpu_memory_utilization vllm_max_model_length "
            "vllm_tensor_parallel_size vllm_importance_sampling_correction vllm_importance_sampling_mode vllm_importance_sampling_clip_max "
            "vllm_importance_sampling_clip_min vllm_importance_sampling_cap",
            "vLLM is a CUDA inference server, not a dependency here; grpo-lm samples with its fast_decoder or transformers' generate"),
    **_each("use_liger_kernel liger_kernel_config", "Liger's kernels are Triton programs for CUDA GPUs; the fused loss here is fast_decoder's"),
    **_each("deepspeed ds3_gather_for_generation", "DeepSpeed is not a dependency here; grpo-lm shards a model with FSDP2 (fsdp)"),
    **_each("push_to_hub hub_token hub_private_repo hub_model_id hub_strategy hub_always_push hub_revision log_completions_hub_repo "
            "trackio_space_id trackio_bucket_id trackio_static_space_id",
            "an upload to the Hugging Face Hub; grpo-lm runs offline and writes everything into output_dir"),
    "fp16": "float16 training needs CUDA's gradient scaler; bf16 is the mixed precision here",
    "fp16_full_eval": "a float16 copy of the model for evaluation needs a CUDA GPU; bf16 covers the evaluation's forwards",
    "tf32": "TF32 is a matmul mode of NVIDIA Ampere and later GPUs",
}
"""Unimplemented TRL options that need what grpo-lm does not have (vLLM, Liger, DeepSpeed, the hub, CUDA-only modes), each
with its reason; each is accepted only at TRL's default."""


NOT_IMPLEMENTED: dict[str, str] = {
    **_each("torch_compile torch_compile_backend torch_compile_mode",
            "not implemented: fast_decoder's own kernels are the fast path here, and a compiled model would leave it"),
    **_each("use_transformers_continuous_batching transformers_continuous_batching_config use_transformers_paged cache_implementation",
            "not implemented: another of transformers' generation engines; grpo-lm samples with fast_decoder or generate"),
    "auto_find_batch_size": "not implemented: a batch that does not fit in memory stops the run; set gradient_accumulation_steps",
    "bf16_full_eval": "not implemented: evaluation runs the training model itself, so that its scores are the policy's; bf16 covers its forwards",
    "neftune_noise_alpha": "not implemented: NEFTune's embedding noise is a supervised fine-tuning method",
    "router_aux_loss_coef": "not implemented: a mixture-of-experts router's loss; no such model family is covered here",
    "optim_target_modules": "not implemented: it selects the layers of GaLore / APOLLO optimizers, which are not taken here",
    "ignore_data_skip": "not implemented: a resumed run restores its prompt stream exactly, as it was at the checkpoint",
    "restore_callback_states_from_checkpoint": "not implemented: callbacks start fresh in a resumed run",
    "save_on_each_node": "not implemented: the main process writes the checkpoints, on one node",
    "eval_delay": "not implemented: evaluation runs on eval_strategy's schedule from the first step",
    "log_unique_prompts": "not implemented: completions.jsonl and the tracker's table log every completion",
    "logging_strategy": "not implemented: a run writes a metrics row every logging_steps",
    "per_device_eval_batch_size": "not implemented: the greedy evaluation decodes 256 prompts at a time",
    "save_only_model": "not implemented: a checkpoint holds what resuming needs (optimizer, schedule, RNG)",
    "cast_lm_head_to_fp32": "not implemented: the log-probs are float32 already unless dtype is bfloat16 / float16",
    **_each("data_seed shuffle_dataset train_sampling_strategy",
            "not implemented: the prompt stream is shuffled with seed, and the run is repeatable from it"),
    "load_best_model_at_end": "not implemented: final/ is the last step's model (EarlyStoppingCallback takes metric_for_best_model)",
    "project": "not implemented: a tracker's project is grpo-lm, or WANDB_PROJECT / TRACKIO_PROJECT",
    "torch_empty_cache_steps": "not implemented: the CUDA cache is left to PyTorch",
    "average_tokens_across_devices": "not implemented: the loss is normalised by the token count over all processes (TRL's default, true)",
    **_each("activation_checkpointing_kwargs gradient_checkpointing_kwargs",
            "not implemented: activation checkpointing is non-reentrant ({'use_reentrant': False} is taken)"),
    **_each("accelerator_config parallelism_config fsdp_config ddp_backend ddp_timeout",
            "not implemented: the launcher and accelerate's config file set up the processes (fsdp shards the model)"),
    "remove_unused_columns": "not implemented: every dataset column reaches the reward functions (TRL's default, false)",
}
"""Unimplemented TRL options that could run here but are not built, each with what grpo-lm does instead; each is accepted
only at TRL's default."""


NO_EFFECT: dict[str, str] = {
    **_each("do_train do_eval do_predict", "read by example scripts, never by the Trainer"),
    "resume_from_checkpoint": "the Trainer never reads it; pass it to train(resume_from_checkpoint=...), or set resume",
    "local_rank": "the launcher's; each process reads LOCAL_RANK from its environment",
    **_each("label_smoothing_factor label_names prediction_loss_only include_for_metrics batch_eval_metrics eval_do_concat_batches "
            "eval_use_gather_object eval_accumulation_steps",
            "Trainer's supervised loss and prediction loop, which GRPO's loss and grpo-lm's greedy evaluation do not use"),
    "length_column_name": "only read for length-grouped sampling, which is not taken here",
    **_each("dataloader_drop_last dataloader_num_workers dataloader_pin_memory dataloader_persistent_workers dataloader_prefetch_factor "
            "dataloader_multiprocessing_context dataloader_in_order",
            "the prompts are drawn from memory in the run's own order; there is no DataLoader"),
    **_each("ddp_find_unused_parameters ddp_bucket_cap_mb ddp_broadcast_buffers ddp_static_graph",
            "DDP wrapper settings; grpo-lm sums the processes' gradients with one all-reduce of its own, with no DDP wrapper"),
    **_each("debug skip_memory_metrics log_level log_level_replica log_on_each_node logging_nan_inf_filter include_num_input_tokens_seen",
            "what the Trainer prints; grpo-lm's log, metric names and num_tokens are fixed (docs/metrics.md)"),
    "pad_to_multiple_of": "padding is masked out of every loss and metric; the batch is padded to its longest sequence",
    "log_multimodal": "there are no image inputs to log",
    "use_cache": "sampling always keeps a KV cache, and the training forwards never need one",
    "eval_on_start": "a run that evaluates always evaluates before its first step",
    "enable_jit_checkpoint": "a run always saves a checkpoint when it is sent SIGTERM or SIGINT",
}
"""TRL options that change nothing here, each with the reason: accepted at any value."""


SAME_HERE: dict[str, tuple[Any, ...]] = {
    "gradient_checkpointing_kwargs": ({"use_reentrant": False},),  # gradient_checkpointing is always non-reentrant here
}
"""Values of unimplemented TRL options, other than TRL's default, that describe what grpo-lm does anyway."""


UNIMPLEMENTED_VALUES: dict[str, tuple[str, ...]] = {
    "lr_scheduler_type": ("cosine_with_restarts", "polynomial", "inverse_sqrt", "reduce_lr_on_plateau", "cosine_with_min_lr",
                          "cosine_warmup_with_min_lr", "warmup_stable_decay", "greedy"),
}
"""Values of options grpo-lm implements that name a TRL variant it does not."""


def changes_nothing(name: str, value: Any) -> bool:
    """Whether ``name`` is a TRL option grpo-lm does not implement that leaves the run as it is at ``value``: one with no
    effect here (:data:`NO_EFFECT`, any value), or one given at TRL's default or at a value in :data:`SAME_HERE`.

    >>> changes_nothing("use_vllm", False), changes_nothing("use_vllm", True), changes_nothing("no_such_option", None)
    (True, False, False)
    >>> changes_nothing("gradient_checkpointing_kwargs", {"use_reentrant": False}), changes_nothing("dataloader_num_workers", 4)
    (True, True)
    """
    if name not in UNIMPLEMENTED:
        return False
    return name in NO_EFFECT or any(same_value(value, v) for v in (UNIMPLEMENTED[name], *SAME_HERE.get(name, ())))


def why_not(name: str) -> str:
    """The reason an unimplemented TRL option is refused at any value but TRL's default."""
    return CANNOT_RUN_HERE.get(name) or NOT_IMPLEMENTED[name]


def same_value(value: Any, expected: Any) -> bool:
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
    """Turn TRL's names into ours where they overlap: batch size, warm-up ratio, checkpointing, greater_is_better's default;
    refuse the two given at odds."""
    if cfg.activation_checkpointing is not None:
        cfg.gradient_checkpointing = cfg.activation_checkpointing
    if cfg.warmup_ratio is not None:
        if not 0 <= cfg.warmup_ratio < 1:
            raise ConfigError(f"warmup_ratio: must be in [0, 1), got {cfg.warmup_ratio}")
        if cfg.warmup_steps not in (0, cfg.warmup_ratio):
            raise ConfigError("warmup_ratio: set warmup_ratio or warmup_steps, not both")
        cfg.warmup_steps = cfg.warmup_ratio
    if cfg.greater_is_better is None and cfg.metric_for_best_model is not None:  # TrainingArguments' rule
        cfg.greater_is_better = not cfg.metric_for_best_model.endswith("loss")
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
