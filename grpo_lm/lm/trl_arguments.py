"""TRL's ``GRPOTrainer`` arguments beyond the config, turned into what the run needs: ``model`` (a path or a loaded model),
``peft_config``, ``reward_funcs`` with ``reward_processing_classes`` (a loaded reward set), ``tools`` /
``environment_factory`` (an environment class) and ``optimizers`` (a user's optimizer and schedule). Each refuses, in one line
naming the argument, what it cannot take, before anything is written.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from accelerate import PartialState
from peft import LoraConfig
from transformers import PreTrainedModel, PreTrainedTokenizerBase

from grpo_lm.config import GRPOConfig
from grpo_lm.errors import ConfigError, EnvironmentFailure
from grpo_lm.lm.environments import Environment, FactoryEnvironment, ToolEnvironment, factory_environment, function_tools, load_environment
from grpo_lm.lm.preparation import environment_spec
from grpo_lm.lm.preparation import reward_names as default_reward_names
from grpo_lm.lm.reward_models import RewardModelOptions, reward_set
from grpo_lm.lm.scoring import RewardSet

RewardFuncs = str | Callable[..., Any] | PreTrainedModel | list[str | Callable[..., Any] | PreTrainedModel]
"""What ``reward_funcs`` takes: a registered name or spec, a callable, a reward model (its directory, hub id or the loaded
model), or a list of them."""
RewardTokenizers = PreTrainedTokenizerBase | list[PreTrainedTokenizerBase | None]
"""TRL's ``reward_processing_classes``: a reward model's tokenizer, or one entry per reward function (None: a function, or a
model's own tokenizer)."""


def model_argument(cfg: GRPOConfig, model: str | PreTrainedModel | None) -> PreTrainedModel | None:
    """A path or hub id becomes ``model_name_or_path``; a loaded model is returned to be trained as it is."""
    if model is None:
        return None
    if isinstance(model, (str, Path)):
        cfg.model_name_or_path = str(model)
        return None
    if not isinstance(model, PreTrainedModel):
        raise ConfigError(f"model: expected a path, a hub id or a transformers PreTrainedModel, got {type(model).__name__}")
    cfg.model_name_or_path = str(getattr(model, "name_or_path", "") or type(model).__name__)
    return model


def peft_argument(cfg: GRPOConfig, peft_config: LoraConfig | None) -> LoraConfig | None:
    """A ``peft_config`` turns on ``use_peft`` and is the adapter's config; its numbers are written into the config's LoRA fields."""
    if peft_config is None:
        return None
    if not isinstance(peft_config, LoraConfig):
        raise ConfigError(f"peft_config: expected a peft.LoraConfig, got {type(peft_config).__name__}")
    defaults = GRPOConfig()
    lora_fields = ("lora_r", "lora_alpha", "lora_dropout", "lora_target_modules")
    if cfg.use_peft and any(getattr(cfg, name) != getattr(defaults, name) for name in lora_fields):
        raise ConfigError("peft_config: the config's lora_* options are set too; give the adapter in one place")
    targets = peft_config.target_modules
    cfg.use_peft, cfg.lora_r, cfg.lora_alpha, cfg.lora_dropout = True, peft_config.r, peft_config.lora_alpha, peft_config.lora_dropout
    cfg.lora_target_modules = sorted(targets) if isinstance(targets, (list, set, tuple)) else []
    return peft_config


def optimizers_argument(cfg: GRPOConfig, optimizers: tuple[Any, Any] | None, model: PreTrainedModel | None,
                        sharded: bool) -> tuple[Any, Any]:
    """Trainer's ``optimizers=(optimizer, scheduler)``: a torch optimizer over parameters of the loaded ``model``, and its
    schedule (None: ``lr_scheduler_type``'s, over that optimizer). Refused in one line where it cannot hold the parameters
    that train: under fsdp (the trainer shards the model after the optimizer was built), under LoRA (the trainer adds the
    adapter), or with a model given by name (the trainer loads it)."""
    optimizer, scheduler = (None, None) if optimizers is None else tuple(optimizers)
    if optimizer is None:
        if scheduler is not None:
            raise ConfigError("optimizers: a scheduler without its optimizer; give (optimizer, scheduler) or (optimizer, None)")
        return None, None
    why = ("fsdp shards the model inside the trainer, after the optimizer was built over its whole parameters" if sharded
           else "the trainer adds the LoRA adapter, so an optimizer built before cannot hold its parameters" if cfg.use_peft
           else "the model is given by name and loaded inside the trainer; pass the loaded model as model=" if model is None else None)
    if why is None and not isinstance(optimizer, torch.optim.Optimizer):
        why = f"expected a torch.optim.Optimizer, got {type(optimizer).__name__}"
    if why is None:
        own = {id(p) for p in model.parameters()}
        if not all(id(p) in own for group in optimizer.param_groups for p in group["params"]):
            why = "the optimizer holds parameters that are not the model's; build it over model.parameters() of the model= you pass"
    if why is not None:
        raise ConfigError(f"optimizers: not taken here: {why}; leave optimizers out and the trainer builds AdamW from the config")
    return optimizer, scheduler


def reward_entries(cfg: GRPOConfig, reward_funcs: RewardFuncs | None) -> list[Any]:
    """The reward functions to load: the API's, else the config's names, else the task's default."""
    if reward_funcs is None:
        return default_reward_names(cfg)
    if cfg.reward_funcs:
        raise ConfigError("reward_funcs: given both to the trainer and in the config; give them in one place")
    return list(reward_funcs) if isinstance(reward_funcs, (list, tuple)) else [reward_funcs]


def build_environment(cfg: GRPOConfig, reward_names: Sequence[str], tools: Sequence[Callable[..., Any]] | None,
                      environment_factory: Callable[[], Any] | None
                      ) -> tuple[str | None, Callable[[], Environment] | None, list[dict[str, Any]] | None]:
    """The episodes' environment (its name and class) and its tools' schemas, or (None, None, None) for single-turn; what it
    cannot run with is refused. TRL's ``tools=`` and ``environment_factory=`` are wrapped as :class:`ToolEnvironment`\\ s.
    ``reward_names`` are the loaded reward functions' (an environment of tools needs one to score its final answer)."""
    spec = environment_spec(cfg)
    if (tools or environment_factory is not None) and cfg.environment:
        raise ConfigError(f"environment: '{cfg.environment}' is set, and tools= or environment_factory= is given too; give the "
                          "environment in one place")
    if isinstance(environment_factory, Mapping):
        raise ConfigError("environment_factory: a dict of factories (an environment chosen per row) is not implemented; give one "
                          "factory, or one environment class that reads the row in reset")
    if tools is not None and not isinstance(tools, (list, tuple)):
        raise ConfigError(f"tools: expected a list of functions, got {type(tools).__name__}")
    if environment_factory is not None:
        name, cls = getattr(environment_factory, "__name__", type(environment_factory).__name__), factory_environment(
            environment_factory, tools or ())
    elif tools:
        if not reward_names:
            raise ConfigError("tools: the final answer is scored by the reward functions, and none is given; pass reward_funcs")
        name, cls = "tools", function_tools(tools)
    elif spec is None:
        return None, None, None
    else:
        name, cls = load_environment(spec)
        # The CLI's rule for a task's settings (none with dataset_name), asked of this config; a named environment brings none.
        needed = 0 if cfg.environment else cfg.presets({"task": cfg.task, "dataset_name": cfg.dataset_name}).get("max_completion_length", 0)
        if cfg.max_completion_length < needed:  # the CLI presets it; a Python config can leave the global 8
            raise ConfigError(f"max_completion_length: {cfg.max_completion_length} is too short for a turn of the {cfg.task} task, "
                              f"which needs {needed} (a tool call is longer than its answer); set max_completion_length={needed}, "
                              f"or train with --config configs/{cfg.task}.yaml")
    if isinstance(cls, type) and issubclass(cls, ToolEnvironment):  # the config's limit holds for every tool, a plug-in's too
        cls = type(cls.__name__, (cls,), {"tool_timeout": cfg.tool_timeout, "__module__": cls.__module__})
    if cfg.dynamic_sampling:
        raise ConfigError("dynamic_sampling: not implemented with an environment; switch one of them off")
    try:  # one instance now, so that a tool that cannot be described is refused before the output directory is touched
        probe = cls()
    except ConfigError:
        raise
    except Exception as exc:  # noqa: BLE001 - user code; named
        raise EnvironmentFailure(f"environment '{name}' raised {type(exc).__name__} when constructed: {exc}; fix the environment") from None
    if isinstance(probe, FactoryEnvironment) and not reward_names and not callable(getattr(probe.env, "get_reward", None)):
        raise ConfigError(f"environment_factory: its {type(probe.env).__name__} has no get_reward method and no reward_funcs are "
                          "given, so nothing scores an episode; add get_reward() or pass reward_funcs")
    schemas = probe.schemas if isinstance(probe, ToolEnvironment) and probe.schemas else None
    return name, cls, schemas


def load_rewards(cfg: GRPOConfig, reward_funcs: RewardFuncs | None, reward_processing_classes: RewardTokenizers | None = None,
                 tools: Sequence[Callable[..., Any]] | None = None, environment_factory: Callable[[], Any] | None = None
                 ) -> tuple[RewardSet, list[Any]]:
    """The reward set, and what summary.json's config records as reward_funcs: the specs that ran (the task's default ones
    included), a Python callable or a loaded model by its name. With TRL's ``tools`` or ``environment_factory`` and no reward
    functions anywhere, the environment owns the reward, as a named one does. Reward models (with TRL's
    ``reward_processing_classes``) run on this process's device, in the policy's dtype, ``micro_batch_size`` rows a forward. Each
    call may run ``reward_timeout`` seconds."""
    given_env = bool(tools) or environment_factory is not None
    entries = [] if reward_funcs is None and given_env and not cfg.reward_funcs else reward_entries(cfg, reward_funcs)
    models = RewardModelOptions(device=PartialState().device, dtype=cfg.dtype, trust_remote_code=cfg.trust_remote_code,
                                batch_size=cfg.micro_batch_size, chat_template_kwargs=dict(cfg.chat_template_kwargs or {}))
    rewards = reward_set(entries, cfg.reward_weights, cfg.reward_kwargs, reward_processing_classes, models, cfg.reward_timeout)
    return rewards, [e if isinstance(e, str) else name for e, name in zip(entries, rewards.names)]
