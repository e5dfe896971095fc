"""The LM-mode GRPO loop: sample G completions per prompt, score, normalise in the group, update.

:class:`GRPOTrainer` has TRL's signature, ``GRPOTrainer(model, reward_funcs, args=GRPOConfig(...),
train_dataset=..., eval_dataset=..., processing_class=..., peft_config=...)``, and the CLI's
``grpo-lm train`` is this same class given a config alone: there is one trainer. A conversational
dataset (prompts as message lists) is rendered with the tokenizer's chat template, and rewards
then get TRL's conversational ``prompts`` and ``completions`` (:mod:`grpo_lm.lm.chat`). With an environment (a named
one, or TRL's ``tools=`` / ``environment_factory=``) each completion is a multi-turn episode
(:mod:`grpo_lm.lm.environments`), through the chat template for conversational prompts.

One *step* is one generation round over ``prompts_per_step`` prompts (N*G completions), followed
by ``num_iterations`` optimizer updates on that batch. The maths lives elsewhere and is shared:
advantages in :mod:`grpo_lm.advantages`, the loss in :mod:`grpo_lm.losses`; this module only moves
tensors between the model, the reward functions and those functions.

Departures from TRL's GRPOTrainer, on purpose: a step is a generation round, not an optimizer
update, so ``max_steps`` counts rounds; micro-batching (``micro_batch_size``) splits only the
forward/backward, and the loss normalisers are those of the whole round, so it never changes the
update.

Data parallel (``torchrun`` or ``accelerate launch`` with N processes) splits each step's prompts
into shards of whole groups, gathers the rewards before any group statistic, and sums the
gradients once per update: :mod:`grpo_lm.lm.distributed`. The main process alone evaluates and
writes metrics, completions, checkpoints and the final model.

With ``use_peft`` the policy is a LoRA adapter (peft) on the frozen model: the optimizer holds only
the adapter's weights, checkpoints save only the adapter, and the KL reference is the same model
with the adapter switched off, so LoRA never stores a second copy of the model.

Faults stop the run with its checkpoints intact: a reward function that misbehaves, or
``max_nonfinite_steps`` optimizer updates in a row with a NaN or inf loss or gradient (each one is
skipped, so the parameters never take a non-finite value). SIGINT and SIGTERM save a checkpoint
at the end of the step in progress, then stop.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import json
import math
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from datetime import datetime
from pathlib import Path
from typing import Any

import torch
from accelerate import Accelerator, PartialState
from accelerate.utils import set_seed
from datasets import Dataset, DatasetDict
from peft import LoraConfig
from tqdm.auto import tqdm
from transformers import PreTrainedModel, PreTrainedTokenizerBase, get_scheduler

from grpo_lm.advantages import EMABaseline, group_advantages, group_stats, informative_groups
from grpo_lm.checkpoints import (
    StopSignals,
    check_run_dir,
    last_checkpoint_note,
    load_model_weights,
    load_scheduler_state,
    prepare_run_dir,
    resume_checkpoint,
    save_checkpoint,
    set_rng_state,
)
from grpo_lm.config import GRPOConfig
from grpo_lm.errors import ConfigError, EnvironmentFailure, NonFiniteLossError, RewardFunctionError, TrainingInterrupted
from grpo_lm.launch import process_state
from grpo_lm.lm import distributed as dist
from grpo_lm.lm import fast_decoder, fsdp
from grpo_lm.lm.chat import check_chat_template, check_chat_tools, is_conversational, render_prompts, reward_completions
from grpo_lm.lm.environments import (
    ChatEpisodes,
    Environment,
    Episodes,
    FactoryEnvironment,
    ToolEnvironment,
    factory_environment,
    function_tools,
    load_environment,
    run_episodes,
)
from grpo_lm.lm.evaluation import evaluate
from grpo_lm.lm.generation import Rollout, sample, select_rollouts, token_logprobs
from grpo_lm.lm.models import (
    add_lora_adapter,
    enable_gradient_checkpointing,
    load_model_and_tokenizer,
    load_tokenizer,
    ready_tokenizer,
    resolve_model_path,
)
from grpo_lm.lm.scoring import RewardSet
from grpo_lm.lm.tasks import builtin_task_data, get_task, has_answers, is_correct, load_user_data, overlapping_prompts, prepare_splits
from grpo_lm.lm.tiny_model import BUILTIN_TINY
from grpo_lm.losses import policy_loss
from grpo_lm.outputs import JsonlWriter, peak_memory_mb, plot_training_curves, read_jsonl, write_json
from grpo_lm.trackers import TRACKER_DIRS, Tracker, check_tracker, start_tracker

RUN_MARKERS = ("metrics.jsonl", "summary.json", "final")
RewardFuncs = str | Callable[..., Any] | list[str | Callable[..., Any]]
"""What ``reward_funcs`` takes: a registered name or spec, a callable, or a list of them."""


def load_data(cfg: Any, train_dataset: Dataset | None = None, eval_dataset: Dataset | None = None) -> tuple[DatasetDict, str]:
    """Train/test splits (the API's datasets, else the config's dataset or task), and a key naming that data."""
    if train_dataset is not None:
        if cfg.dataset_name:
            raise ConfigError("train_dataset: also given dataset_name; give the data once")
        data = prepare_splits(train_dataset, eval_dataset, name="train_dataset", prompt_column=cfg.prompt_column,
                              answer_column=cfg.answer_column, eval_fraction=cfg.eval_fraction, seed=cfg.seed, option="train_dataset")
        # datasets fingerprints a table by its content (and a split by its input and arguments): the built-in model's cache key.
        return data, f"dataset-fingerprint:{data['train']._fingerprint}"
    if eval_dataset is not None:
        raise ConfigError("eval_dataset: given without train_dataset; pass train_dataset too")
    if cfg.dataset_name:
        data = load_user_data(cfg.dataset_name, prompt_column=cfg.prompt_column, answer_column=cfg.answer_column,
                              train_split=cfg.dataset_train_split, test_split=cfg.dataset_test_split,
                              eval_fraction=cfg.eval_fraction, seed=cfg.seed)
        return data, f"dataset:{Path(cfg.dataset_name).resolve() if Path(cfg.dataset_name).exists() else cfg.dataset_name}"
    return builtin_task_data(cfg.task), f"task:{cfg.task}"


def environment_spec(cfg: Any) -> str | None:
    """The configured environment, or the built-in task's own (None: single-turn). ``eval`` and ``generate`` have no
    ``environment`` option: there it is the task's."""
    if getattr(cfg, "environment", None):
        return cfg.environment
    return get_task(cfg.task).environment if not cfg.dataset_name else None


def reward_names(cfg: Any) -> list[str]:
    """The configured reward functions, or the task's default ones (none with an environment, which owns the reward)."""
    if cfg.reward_funcs:
        return list(cfg.reward_funcs)
    if environment_spec(cfg) is not None:
        return []
    return list(get_task(cfg.task).default_rewards) if not cfg.dataset_name else ["exact_match"]


def prepare_model(cfg: Any, data: DatasetDict, data_key: str, log: Any = print, model: PreTrainedModel | None = None,
                  tokenizer: PreTrainedTokenizerBase | None = None) -> tuple[Any, Any, str]:
    """Resolve, build if needed, and load the policy model and tokenizer (either may be given, loaded, as in the API).

    Conversational data needs a chat template; its absence is refused here, naming the model.
    """
    def progress(step: int, acc: float) -> None:
        log(f"  warm start step {step}: validation accuracy {acc:.3f} (target {cfg.warmstart_target_accuracy})")

    if model is not None:
        path = cfg.model_name_or_path
        tokenizer = ready_tokenizer(tokenizer, path) if tokenizer is not None else load_tokenizer(path, trust_remote_code=cfg.trust_remote_code)
    else:
        if cfg.model_name_or_path == BUILTIN_TINY:
            if not has_answers(data):
                raise ConfigError(f"model_name_or_path: {BUILTIN_TINY} is warm-started on the data's answers, and it has no "
                                  f"'{cfg.answer_column}' column; give answer_column or a model of your own")
        path = resolve_model_path(cfg.model_name_or_path, train=data["train"], data_key=data_key,
                                  warmstart_target_accuracy=cfg.warmstart_target_accuracy,
                                  warmstart_max_steps=cfg.warmstart_max_steps, warmstart_learning_rate=cfg.warmstart_learning_rate,
                                  max_completion_length=cfg.max_completion_length, gguf_file=cfg.gguf_file, progress=progress, log=log)
        model, tokenizer = load_model_and_tokenizer(path, dtype=cfg.dtype, trust_remote_code=cfg.trust_remote_code, tokenizer=tokenizer)
    if is_conversational(data["train"][0]["prompt"]):
        check_chat_template(tokenizer, path)
    return model, tokenizer, path


def check_prompt_lengths(model: Any, tokenizer: Any, data: DatasetDict, max_prompt_length: int | None, max_completion_length: int,
                         chat_template_kwargs: Mapping[str, Any] | None = None, length_option: str = "max_completion_length") -> None:
    """Refuse, before any training, a prompt longer than max_prompt_length tokens (after the chat template; None: no cap),
    or one whose completion would run past the model's context (positions it was never trained on, or an
    index error in a model with learned position embeddings). ``length_option`` names what ``max_completion_length`` is
    (an episode's is its transcript's, ``max_transcript_length``)."""
    context = getattr(model.config, "max_position_embeddings", None)
    for split in ("train", "test"):
        prompts = render_prompts(tokenizer, list(data[split]["prompt"]), chat_template_kwargs)
        # verbose=False: the tokenizer's own warning about long inputs would be a second, vaguer message.
        lengths = [len(ids) for ids in tokenizer(prompts, add_special_tokens=False, verbose=False)["input_ids"]]
        longest = max(lengths)
        i = lengths.index(longest)
        if max_prompt_length is not None and longest > max_prompt_length:
            raise ConfigError(f"max_prompt_length: {split} row {i} has a {longest}-token prompt; raise max_prompt_length or shorten it")
        if context is not None and longest + max_completion_length > context:
            raise ConfigError(f"{length_option}: {split} row {i} has a {longest}-token prompt, which with {max_completion_length} "
                              f"completion tokens passes the model's {context}-token context; shorten the prompt or lower {length_option}")


def frac_pos_adv_incorrect(advantages: torch.Tensor, correct: torch.Tensor) -> float | None:
    """Fraction of incorrect completions that got a positive advantage (None if none was incorrect).

    This is the pathology of group-relative baselines under graded rewards: a wrong answer that
    beats its group's mean is reinforced. CoRPO (``corpo_threshold``) drives it to 0.
    """
    wrong = correct.to(advantages.device) == 0
    if not wrong.any():
        return None
    return float((advantages[wrong] > 0).float().mean())


def _fmt(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.3f}"


class GRPOTrainer:
    """GRPO on a causal LM, with TRL's signature; ``.train()`` runs it and returns the summary.

    Every argument may be left out, so that a config alone describes a run, as ``grpo-lm train``
    gives it: ``model`` is then ``args.model_name_or_path``, ``reward_funcs`` is ``args.reward_funcs``
    (or the task's default), and the data is ``args.dataset_name`` (or ``args.task``).

    Args:
        model: a local path or hub id, or a loaded ``PreTrainedModel``.
        reward_funcs: a callable, a registered name or spec (``grpo-lm rewards``), or a list of them.
        args: a :class:`grpo_lm.GRPOConfig`; TRL's option names are fields of it.
        train_dataset: a ``datasets.Dataset`` with a ``prompt`` column (text or messages) and, for accuracy, ``answer``.
        eval_dataset: the held-out ``Dataset``; without it ``eval_fraction`` of ``train_dataset`` is held out.
        processing_class: the tokenizer; default the model's own.
        peft_config: a ``peft.LoraConfig``: train that adapter instead of every weight (``use_peft``).
        tools: TRL's ``tools``: typed, docstringed functions the model may call (the chat template's ``<tool_call>`` format for
            conversational prompts, ``<tool>name(args)</tool>`` for text); the final answer is scored by ``reward_funcs``.
        environment_factory: TRL's ``environment_factory``: makes one object per episode, whose public methods are its tools,
            ``reset(**row)`` returns text for the prompt, and an optional ``get_reward()`` scores the episode; rewards get the
            objects as ``environments`` (:class:`grpo_lm.lm.environments.FactoryEnvironment`).
        log: where progress lines go.
    """

    def __init__(self, model: str | PreTrainedModel | None = None, reward_funcs: RewardFuncs | None = None, args: GRPOConfig | None = None,
                 train_dataset: Dataset | None = None, eval_dataset: Dataset | None = None,
                 processing_class: PreTrainedTokenizerBase | None = None, peft_config: LoraConfig | None = None,
                 tools: Sequence[Callable[..., Any]] | None = None, environment_factory: Callable[[], Any] | None = None, log: Any = print):
        cfg = args if args is not None else GRPOConfig()
        if not isinstance(cfg, GRPOConfig):
            raise ConfigError(f"args: expected a grpo_lm.GRPOConfig, got {type(cfg).__module__}.{type(cfg).__name__}; "
                              "build grpo_lm.GRPOConfig, which takes TRL's option names")
        self.cfg = cfg
        # The data is a built-in task: the options not given take the task's preset, as on the command line (grpo_lm.config).
        self.builtin_data = train_dataset is None and eval_dataset is None and not cfg.dataset_name
        if self.builtin_data:
            cfg.apply_presets()
        given_model = self._model_argument(model)
        self.peft_config = self._peft_argument(peft_config)
        # The process group comes first: the processes agree on the output directory, and only the main one talks.
        state, on_cpu = process_state(cfg.device)
        self.is_main = state.is_main_process
        self.log = log if self.is_main else (lambda *args, **kwargs: None)
        self.num_shards = state.num_processes * cfg.gradient_accumulation_steps
        if cfg.prompts_per_step % self.num_shards:
            raise ConfigError(f"prompts_per_step: {cfg.prompts_per_step} prompts do not split evenly into {state.num_processes} processes "
                              f"x {cfg.gradient_accumulation_steps} accumulation steps; make it a multiple of {self.num_shards}")
        if cfg.dynamic_sampling and state.num_processes > 1:
            raise ConfigError("dynamic_sampling: refills the whole batch in rounds on one process; run it with a single process")
        self.reshard = fsdp.sharding(cfg.fsdp)  # FSDP2's reshard_after_forward, None when the model is not sharded
        self.sharded = self.reshard is not None
        if self.sharded and cfg.use_peft:
            raise ConfigError("use_peft: LoRA under fsdp is not implemented; shard the full model (use_peft: false), "
                              "or train the adapter with plain data parallel (no fsdp)")
        # Everything that can be checked is checked before the output directory is touched: an error
        # never leaves a half-made run, nor deletes the run that --overwrite would have replaced.
        check_tracker(cfg.report_to)
        given_env = bool(tools) or environment_factory is not None  # TRL's arguments: the environment owns the reward, as a named one does
        entries = [] if reward_funcs is None and given_env and not cfg.reward_funcs else self._reward_entries(reward_funcs)
        self.rewards = RewardSet.from_specs(entries, cfg.reward_weights, cfg.reward_kwargs)
        # What summary.json's config records as reward_funcs: the specs that ran (the task's default ones included),
        # and a Python callable by its name.
        self.reward_specs = [e if isinstance(e, str) else name for e, name in zip(entries, self.rewards.names)]
        # The held-out line and plot lead with exact-match accuracy for a built-in task or the default reward (itself an exact
        # match), and with the rewards the user chose otherwise: those are what the run optimises.
        self.own_rewards = not self.builtin_data and (reward_funcs is not None or bool(cfg.reward_funcs))
        self.data_name = cfg.task if self.builtin_data else cfg.dataset_name if cfg.dataset_name else "train_dataset"
        self.data, data_key = load_data(cfg, train_dataset, eval_dataset)
        self.env_name, self.env, env_tools = self._environment(tools, environment_factory)
        self.has_answers = has_answers(self.data)
        cfg.resolve_max_steps(len(self.data["train"]))
        self.output_dir = self._check_output_dir()
        with state.main_process_first():  # the main process builds and caches the built-in model; the others then load it
            model, self.tokenizer, self.model_path = prepare_model(cfg, self.data, data_key, self.log, model=given_model,
                                                                   tokenizer=processing_class)
        self.chat: ChatEpisodes | None = None
        if self.env is not None and is_conversational(self.data["train"][0]["prompt"]):
            # The template is probed with the environment's tools before anything is written: it must render them, call them
            # in a format implemented here, and extend a conversation token for token.
            tool_format = check_chat_tools(self.tokenizer, self.model_path, env_tools, cfg.chat_template_kwargs)
            self.chat = ChatEpisodes(self.model_path, env_tools, tool_format, dict(cfg.chat_template_kwargs or {}))
        length_option = "max_transcript_length" if self.env is not None else "max_completion_length"  # what follows the prompt
        # Every prompt is rendered with the tools' schemas, which count towards its length.
        check_prompt_lengths(model, self.tokenizer, self.data, cfg.max_prompt_length, getattr(cfg, length_option),
                             {**(cfg.chat_template_kwargs or {}), "tools": env_tools} if self.chat and env_tools else cfg.chat_template_kwargs,
                             length_option=length_option)
        state.wait_for_everyone()  # every process has checked the directory before the main one writes to it
        if self.is_main:
            self._prepare_output_dir()
        self.accelerator = Accelerator(cpu=on_cpu, project_dir=str(self.output_dir))
        # Seeded after the model is ready: whether it was built or loaded from the cache, the run
        # then samples the same way.
        set_seed(cfg.seed)
        self.ref_model = None
        if cfg.beta > 0 and not cfg.use_peft:
            # The reference is the starting policy, frozen; beta == 0 never builds it, and under LoRA
            # it is the policy itself with the adapter switched off (reference_logprobs).
            self.ref_model = copy.deepcopy(model).eval().requires_grad_(False).to(self.accelerator.device)
        if cfg.gradient_checkpointing:
            enable_gradient_checkpointing(model)
        if cfg.use_peft:
            model = add_lora_adapter(model, r=cfg.lora_r, alpha=cfg.lora_alpha, dropout=cfg.lora_dropout,
                                     target_modules=cfg.lora_target_modules, config=self.peft_config)
        # The newest checkpoint whose state and weights both read (its weights are then the model's), after the
        # reference was copied from the starting policy and the adapter added. A sharded run's weights are its DCP
        # shards, which load with the optimizer once the model is sharded (_restore).
        def load_weights(checkpoint: Path) -> None:
            fsdp.check_checkpoint_kind(checkpoint, self.sharded)
            if not self.sharded:
                load_model_weights(model, checkpoint / "model", adapter=cfg.use_peft)

        self.resume_from, self.resume_state = resume_checkpoint(self.output_dir, load_weights, self.log) if cfg.resume else (None, None)
        # Only the trainable parameters: all of them, or under LoRA the adapter's.
        self.prompt_group_size = cfg.num_generations if cfg.share_prompt_forward else 1
        self.fast = self._fast_forward(model)
        if self.sharded:  # before the optimizer is built: it must hold the sharded parameters
            model = fsdp.shard(model, self.accelerator.device, self.reshard)
            if self.ref_model is not None:
                self.ref_model = fsdp.shard(self.ref_model, self.accelerator.device, self.reshard)
        self.trainable = [p for p in model.parameters() if p.requires_grad]
        # torch's fused AdamW (TRL's default too) is one kernel for all tensors: 0.8 ms against 4.3 ms
        # for the built-in model's 38 on this 2-core CPU. FSDP2 keeps the for-each kernel, whose
        # path over its sharded parameters is the tested one.
        fused = not self.sharded and self.accelerator.device.type in ("cpu", "cuda")
        optimizer = torch.optim.AdamW(self.trainable, lr=cfg.learning_rate, weight_decay=cfg.weight_decay, betas=(cfg.adam_beta1, cfg.adam_beta2),
                                      eps=cfg.adam_epsilon, fused=fused or None)
        # The scheduler stays ours, not accelerate's: its wrapper steps once per process per update.
        self.scheduler = get_scheduler(cfg.lr_scheduler_type, optimizer, num_warmup_steps=cfg.num_warmup_updates(),
                                       num_training_steps=cfg.max_steps * cfg.num_iterations)
        # Data parallel without a DDP wrapper: gradients are summed by dist.all_reduce_gradients, or by FSDP2's reduce-scatter.
        self.model, self.optimizer = model.to(self.accelerator.device), optimizer
        self.train_rows = self.data["train"]
        self.eval_rows = (self.data["test"].select(range(min(cfg.eval_size, len(self.data["test"])))).to_list() if cfg.evaluates else [])
        overlap = overlapping_prompts(self.data)
        if overlap:
            self.log(f"warning: {overlap} of the {len(self.data['test'])} held-out prompts also appear in the train split, so held-out "
                     "scores partly measure recall; give a test split of distinct prompts (dataset_test_split or eval_dataset)")
        self.metrics = JsonlWriter(self.output_dir / "metrics.jsonl")
        self.completions_log = JsonlWriter(self.output_dir / "completions.jsonl")
        self.step = 0
        self.prompts_consumed = 0
        self.ema = EMABaseline(cfg.baseline_ema_decay) if cfg.baseline == "ema" else None
        self.completions_sampled = 0
        self.num_tokens = 0
        self.nonfinite_streak = 0  # optimizer updates skipped in a row for a NaN or inf loss or gradient
        self.initial_eval: dict[str, float] | None = None
        self._perm_cache: dict[int, list[int]] = {}
        self._unlogged: list[dict[str, Any]] = []  # metrics rows of the steps since the last written one (logging_steps)
        self.tracker = Tracker()  # report_to's, started by train()

    # ----------------------------------------------------------------------------- set-up ----
    def _model_argument(self, model: str | PreTrainedModel | None) -> PreTrainedModel | None:
        """A path or hub id becomes ``model_name_or_path``; a loaded model is returned to be trained as it is."""
        if model is None:
            return None
        if isinstance(model, (str, Path)):
            self.cfg.model_name_or_path = str(model)
            return None
        if not isinstance(model, PreTrainedModel):
            raise ConfigError(f"model: expected a path, a hub id or a transformers PreTrainedModel, got {type(model).__name__}")
        self.cfg.model_name_or_path = str(getattr(model, "name_or_path", "") or type(model).__name__)
        return model

    def _peft_argument(self, peft_config: LoraConfig | None) -> LoraConfig | None:
        """A ``peft_config`` turns on ``use_peft`` and is the adapter's config; its numbers are written into the config's LoRA fields."""
        if peft_config is None:
            return None
        if not isinstance(peft_config, LoraConfig):
            raise ConfigError(f"peft_config: expected a peft.LoraConfig, got {type(peft_config).__name__}")
        cfg, defaults = self.cfg, GRPOConfig()
        lora_fields = ("lora_r", "lora_alpha", "lora_dropout", "lora_target_modules")
        if cfg.use_peft and any(getattr(cfg, name) != getattr(defaults, name) for name in lora_fields):
            raise ConfigError("peft_config: the config's lora_* options are set too; give the adapter in one place")
        targets = peft_config.target_modules
        cfg.use_peft, cfg.lora_r, cfg.lora_alpha, cfg.lora_dropout = True, peft_config.r, peft_config.lora_alpha, peft_config.lora_dropout
        cfg.lora_target_modules = sorted(targets) if isinstance(targets, (list, set, tuple)) else []
        return peft_config

    def _environment(self, tools: Sequence[Callable[..., Any]] | None, environment_factory: Callable[[], Any] | None
                     ) -> tuple[str | None, Callable[[], Environment] | None, list[dict[str, Any]] | None]:
        """The episodes' environment (its name and class) and its tools' schemas, or (None, None, None) for single-turn; what it
        cannot run with is refused. TRL's ``tools=`` and ``environment_factory=`` are wrapped as :class:`ToolEnvironment`\\ s."""
        cfg = self.cfg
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
            if not self.rewards.names:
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
        if isinstance(probe, FactoryEnvironment) and not self.rewards.names and not callable(getattr(probe.env, "get_reward", None)):
            raise ConfigError(f"environment_factory: its {type(probe.env).__name__} has no get_reward method and no reward_funcs are "
                              "given, so nothing scores an episode; add get_reward() or pass reward_funcs")
        schemas = probe.schemas if isinstance(probe, ToolEnvironment) and probe.schemas else None
        return name, cls, schemas

    def _reward_entries(self, reward_funcs: RewardFuncs | None) -> list[Any]:
        """The reward functions to load: the API's, else the config's names, else the task's default."""
        if reward_funcs is None:
            return reward_names(self.cfg)
        if self.cfg.reward_funcs:
            raise ConfigError("reward_funcs: given both to the trainer and in the config; give them in one place")
        return list(reward_funcs) if isinstance(reward_funcs, (list, tuple)) else [reward_funcs]

    @contextlib.contextmanager
    def _autocast(self) -> Iterator[None]:
        """bf16 (TRL's mixed precision): the forwards under bfloat16 autocast, the weights and the optimizer left in their dtype."""
        with torch.autocast(self.accelerator.device.type, dtype=torch.bfloat16, enabled=self.cfg.bf16):
            yield

    def _fast_forward(self, model: Any) -> bool:
        """Whether sampling and scoring run through fast_decoder (``fast_decoder`` and a model it covers); logs the choice."""
        cfg = self.cfg
        reason = ("fast_decoder is off" if not cfg.fast_decoder else "gradient_checkpointing" if cfg.gradient_checkpointing
                  else "fsdp: its layers must gather their parameters in their own forwards" if self.sharded
                  else fast_decoder.unsupported_reason(model))
        self.log("forward: grpo_lm fast_decoder" if reason is None else f"forward: the model's own ({reason})")
        return reason is None

    def _generation_view(self) -> contextlib.AbstractContextManager[Any]:
        """The policy as generation needs it: its parameters whole (gathered once under FSDP2, for the whole of generation)."""
        return fsdp.gathered(self.model, bool(self.reshard)) if self.sharded else contextlib.nullcontext(self.model)

    def _check_output_dir(self) -> Path:
        """The output directory, refused (untouched) if it holds a run and neither --resume nor --overwrite is given."""
        cfg = self.cfg
        if cfg.output_dir is None:
            cfg.output_dir = str(Path("runs") / f"{self.run_name()}-{datetime.now():%Y%m%d-%H%M%S}")
        out = Path(dist.from_main_process(PartialState(), cfg.output_dir))  # one name, though the clocks may differ by a second
        cfg.output_dir = str(out)
        check_run_dir(out, markers=RUN_MARKERS, resume=cfg.resume, overwrite=cfg.overwrite)
        return out

    def run_name(self) -> str:
        """The default output directory's name: the built-in task's, else the data's and the rewards' (or the environment's)."""
        if self.builtin_data:
            return self.cfg.task
        data = Path(self.cfg.dataset_name).stem if self.cfg.dataset_name else "train_dataset"
        scored = "+".join(self.rewards.names) or (self.env_name or "")
        name = f"{data}-{scored}" if scored else data
        return "".join(c if c.isalnum() or c in "+-_." else "_" for c in name)[:80]

    def run_config(self) -> dict[str, Any]:
        """The config as summary.json and the tracker record it: the reward functions that ran, and no built-in task where
        the data came from elsewhere (``data`` names it then)."""
        return {**dataclasses.asdict(self.cfg), "reward_funcs": self.reward_specs, "task": self.cfg.task if self.builtin_data else None}

    def _prepare_output_dir(self) -> None:
        prepare_run_dir(self.output_dir, own=(*RUN_MARKERS, "completions.jsonl", "training_curves.png", *TRACKER_DIRS), overwrite=self.cfg.overwrite)

    def _restore(self) -> None:
        assert self.resume_from is not None and self.resume_state is not None
        state = self.resume_state
        if self.sharded:
            fsdp.load_checkpoint(self.resume_from, self.model, self.optimizer)
        else:
            self.optimizer.load_state_dict(state["optimizer"])
        load_scheduler_state(self.scheduler, state["scheduler"])
        self.step = state["step"]
        self.prompts_consumed = state["prompts_consumed"]
        if self.ema is not None:
            self.ema.load_state_dict(state["ema"])
        self.completions_sampled = state["completions_sampled"]
        self.num_tokens = state["num_tokens"]
        self.nonfinite_streak = state["nonfinite_streak"]
        self.initial_eval = state["initial_eval"]
        set_rng_state(state["rng"])

    def _checkpoint(self) -> Path:
        self.write_metrics()  # a resumed run starts after this step, so no row of it may wait unwritten
        state = {"scheduler": self.scheduler.state_dict(), "step": self.step,
                 "prompts_consumed": self.prompts_consumed, "ema": self.ema.state_dict() if self.ema is not None else None,
                 "completions_sampled": self.completions_sampled, "num_tokens": self.num_tokens,
                 "nonfinite_streak": self.nonfinite_streak, "initial_eval": self.initial_eval}
        if self.sharded:
            return fsdp.save_checkpoint(self.output_dir, self.step, self.model, self.optimizer, state, self.cfg.save_total_limit or 0, self.is_main)
        state["optimizer"] = self.optimizer.state_dict()
        path = self.output_dir / f"checkpoint-{self.step}"
        if self.is_main:
            path = save_checkpoint(self.output_dir, self.step, self.accelerator.unwrap_model(self.model), self.tokenizer, state,
                                   keep=self.cfg.save_total_limit or 0)
        self.accelerator.wait_for_everyone()
        return path

    # ------------------------------------------------------------------------------- data ----
    def next_prompts(self, n: int) -> list[dict[str, Any]]:
        """The next ``n`` rows of the seeded, per-epoch shuffled train stream; resume needs only the position."""
        size = len(self.train_rows)
        rows = []
        for pos in range(self.prompts_consumed, self.prompts_consumed + n):
            epoch, i = divmod(pos, size)
            if epoch not in self._perm_cache:
                g = torch.Generator().manual_seed(self.cfg.seed * 100_003 + epoch)
                self._perm_cache = {epoch: torch.randperm(size, generator=g).tolist()}
            rows.append(self.train_rows[self._perm_cache[epoch][i]])
        self.prompts_consumed += n
        return rows

    # ------------------------------------------------------------------------------- step ----
    def sample_groups(self, rows: list[dict[str, Any]], seed: int | None = None) -> tuple[Rollout, dict[str, Any]]:
        """Sample G completions per row (under ``seed``, if given) and score them (no advantages yet)."""
        cfg, g = self.cfg, self.cfg.num_generations
        prompts = [r["prompt"] for r in rows for _ in range(g)]  # groups are contiguous: [p0]*G + [p1]*G ...
        columns = {k: [r[k] for r in rows for _ in range(g)] for k in rows[0] if k != "prompt"}
        episodes = None
        with (self._generation_view() as policy, dist.seeded_sampling(seed, self.accelerator.device),
              self._autocast()):
            if self.env is not None:
                episodes = self.episodes(policy, [r for r in rows for _ in range(g)], greedy=False)
                rollout = episodes.rollout
            else:
                rollout = sample(policy, self.tokenizer, prompts, max_completion_length=cfg.max_completion_length,
                                 temperature=cfg.temperature, top_p=cfg.top_p, top_k=cfg.top_k, group_size=self.prompt_group_size,
                                 fast=self.fast, chat_template_kwargs=cfg.chat_template_kwargs, min_new_tokens=cfg.min_completion_length)
        # Every sampled completion counts, also those dynamic sampling drops; the processes sample equal shares.
        self.completions_sampled += len(prompts) * self.accelerator.num_processes
        state = {"step": self.step, "epoch": self.prompts_consumed / len(self.train_rows)}
        if episodes is not None:
            total, per_func = self.episode_rewards(episodes, prompts, columns, state)
        else:
            total, per_func = self.rewards.score(prompts, reward_completions(prompts, rollout.texts), rollout.completion_id_lists(), columns,
                                                 state)
        # Without answers there is no correctness; zeros keep the batch's shape and no accuracy is reported.
        correct = (torch.tensor([is_correct(c, a) for c, a in zip(rollout.texts, columns["answer"])], dtype=torch.float32)
                   if self.has_answers else torch.zeros(len(prompts)))
        batch = {"prompts": prompts, "columns": columns, "total": total, "per_func": per_func, "correct": correct}
        if episodes is not None:
            batch.update(turns=episodes.turns, episode_stats=self._episode_counts(episodes))
        return rollout, batch

    def episodes(self, policy: Any, rows: list[dict[str, Any]], greedy: bool) -> Episodes:
        """One episode per row in the configured environment (sampled, or greedy for evaluation)."""
        cfg = self.cfg
        assert self.env is not None and self.env_name is not None
        return run_episodes(policy, self.tokenizer, rows, self.env, self.env_name, max_turns=cfg.max_turns, chat=self.chat,
                            max_completion_length=cfg.max_completion_length, max_transcript_length=cfg.max_transcript_length,
                            greedy=greedy, temperature=cfg.temperature, top_p=cfg.top_p, top_k=cfg.top_k, fast=self.fast,
                            min_new_tokens=cfg.min_completion_length, row_ids=[r.get("prompt") for r in rows])

    def episode_rewards(self, episodes: Episodes, prompts: list[Any], columns: dict[str, list[Any]],
                        state: dict[str, Any]) -> tuple[torch.Tensor, dict[str, list[float | None]]]:
        """Each episode's reward [B]: the environment's summed rewards plus the weighted reward_funcs over the whole transcript
        (NaN where none has an opinion), and each source's values, the environment's as ``environment``."""
        per_func: dict[str, list[float | None]] = {"environment": list(episodes.rewards)}
        total = torch.tensor([math.nan if r is None else r for r in episodes.rewards], dtype=torch.float32)
        if self.rewards.names:
            # TRL's arguments: a conversation's messages after the prompt as completions, and the environment objects.
            completions = episodes.messages if episodes.messages is not None else episodes.transcripts
            funcs, values = self.rewards.score(prompts, completions, episodes.rollout.completion_id_lists(),
                                               {**columns, "environments": episodes.environments}, state)
            per_func.update(values)
            total = torch.where(total.isnan(), funcs, torch.where(funcs.isnan(), total, total + funcs))
        return total, per_func

    @staticmethod
    def _episode_counts(episodes: Episodes) -> torch.Tensor:
        """[B, 3] model turns, tool calls and tool errors of each episode."""
        return torch.tensor([[sum(t["role"] == "model" for t in ts), c, e]
                             for ts, c, e in zip(episodes.turns, episodes.tool_calls, episodes.tool_errors)], dtype=torch.float32)

    def dynamic_sample(self, rollout: Rollout, batch: dict[str, Any]) -> tuple[Rollout, dict[str, Any], dict[str, float]]:
        """DAPO dynamic sampling: drop all-equal groups, sample more prompts until N groups or the round cap."""
        cfg, g, n = self.cfg, self.cfg.num_generations, self.cfg.prompts_per_step
        parts: list[tuple[Rollout, dict[str, Any], list[int]]] = []
        kept = dropped = rounds = 0
        while True:
            keep = informative_groups(batch["total"].nan_to_num(0.0), g).tolist()
            dropped += keep.count(False)
            groups = [k for k, ok in enumerate(keep) if ok][: n - kept]
            parts.append((rollout, batch, [k * g + j for k in groups for j in range(g)]))
            kept += len(groups)
            if kept >= n or rounds >= cfg.max_dynamic_sampling_rounds:
                break
            rounds += 1
            rollout, batch = self.sample_groups(self.next_prompts(n - kept))
        merged, merged_batch = self.merge_scored(parts)
        return merged, merged_batch, {"dynamic_sampling/dropped_groups": float(dropped), "dynamic_sampling/rounds": float(rounds),
                                      "dynamic_sampling/kept_groups": float(kept)}

    def sample_local_shards(self) -> tuple[Rollout, dict[str, Any], list[slice]]:
        """This process's shards of the step's prompts, sampled and scored, as one batch; and each shard's rows in it.

        A reward function's error is raised on every process, so none is left waiting for the others' rewards.
        """
        cfg = self.cfg
        shards = dist.local_shards(self.next_prompts(cfg.prompts_per_step), self.accelerator.num_processes,
                                   self.accelerator.process_index, cfg.gradient_accumulation_steps)
        parts: list[tuple[Rollout, dict[str, Any]]] = []
        error: RewardFunctionError | None = None
        try:
            for k, rows in shards:
                seed = dist.shard_seed(cfg.seed, self.step, k) if self.num_shards > 1 else None
                parts.append(self.sample_groups(rows, seed))
        except RewardFunctionError as exc:
            error = exc
        if dist.any_process(self.accelerator, error is not None):
            raise error or RewardFunctionError("a reward function failed on another process; its message is above")
        if len(parts) == 1:
            rollout, batch = parts[0]
            return rollout, batch, [slice(0, len(rollout.texts))]
        sizes = [len(r.texts) for r, _ in parts]
        rollout, batch = self.merge_scored([(r, b, list(range(n))) for (r, b), n in zip(parts, sizes)])
        starts = [sum(sizes[:i]) for i in range(len(sizes))]
        return rollout, batch, [slice(a, a + n) for a, n in zip(starts, sizes)]

    def merge_scored(self, parts: list[tuple[Rollout, dict[str, Any], list[int]]]) -> tuple[Rollout, dict[str, Any]]:
        """Rows ``idx`` of each scored (rollout, batch) part, stacked into one: dynamic sampling's rounds, or a process's shards."""
        rollout = select_rollouts([(r, idx) for r, _, idx in parts], self.tokenizer.pad_token_id)
        first = parts[0][1]
        batch: dict[str, Any] = {
            "prompts": [b["prompts"][i] for _, b, idx in parts for i in idx],
            "columns": {k: [b["columns"][k][i] for _, b, idx in parts for i in idx] for k in first["columns"]},
            "per_func": {k: [b["per_func"][k][i] for _, b, idx in parts for i in idx] for k in first["per_func"]},
            "total": torch.cat([b["total"][idx] for _, b, idx in parts]),
            "correct": torch.cat([b["correct"][idx] for _, b, idx in parts]),
        }
        if "turns" in first:
            batch["turns"] = [b["turns"][i] for _, b, idx in parts for i in idx]
            batch["episode_stats"] = torch.cat([b["episode_stats"][idx] for _, b, idx in parts])
        return rollout, batch

    def generate_and_score(self) -> tuple[Rollout, dict[str, Any]]:
        """One step's batch: sample and score (dynamically, if asked), gather the rewards, then attach advantages.

        ``batch`` then holds this process's rows (``prompts``, ``columns``, the rollout) and the whole
        step's statistics, gathered in shard order: ``rewards``, ``advantages``, ``correct``,
        ``per_func``, ``lengths``, ``clipped``, ``num_tokens`` (prompt and completion). ``local`` is this process's rows among those, and
        ``shards`` its shards' rows in its own batch.
        """
        cfg, g = self.cfg, self.cfg.num_generations
        rollout, batch, shards = self.sample_local_shards()
        batch["sampling_stats"] = {}
        if cfg.dynamic_sampling:
            rollout, batch, stats = self.dynamic_sample(rollout, batch)
            batch["sampling_stats"] = stats
            shards = [slice(0, len(rollout.texts))]
        acc = self.accelerator
        b_local = len(rollout.texts)
        offset = acc.process_index * b_local  # equal shares, gathered in process order
        batch.update(
            local=slice(offset, offset + b_local), shards=shards,
            total=dist.gather_tensor(acc, batch["total"]), correct=dist.gather_tensor(acc, batch["correct"]),
            per_func={k: dist.gather_list(acc, v) for k, v in batch["per_func"].items()},
            lengths=dist.gather_tensor(acc, rollout.lengths.float().cpu()), clipped=dist.gather_tensor(acc, rollout.clipped.cpu().float()).bool(),
            num_tokens=dist.sum_over_processes(acc, {"n": float(rollout.prompt_mask.sum() + rollout.attend_mask.sum())})["n"],
        )
        if "episode_stats" in batch:
            batch["episode_stats"] = dist.gather_tensor(acc, batch["episode_stats"])
        abstained = torch.isnan(batch["total"])
        rewards = batch["total"].nan_to_num(0.0)  # [B], the whole step
        ema_value = self.ema.baseline_for(float(rewards.mean())) if self.ema is not None else None
        advantages = group_advantages(rewards, g, scale=cfg.scale_rewards, unbiased_std=cfg.unbiased_std,
                                      corpo_threshold=cfg.corpo_threshold, baseline=cfg.baseline, ema_value=ema_value)
        if self.ema is not None:
            self.ema.update(float(rewards.mean()))
        advantages[abstained] = 0.0  # no function had an opinion: no push either way
        batch.update(rewards=rewards, advantages=advantages)
        if cfg.mask_truncated_completions:
            # DAPO: a completion cut off at max_completion_length is not a judged answer; keep it out of the loss.
            rollout.completion_mask = rollout.completion_mask * (~rollout.clipped).unsqueeze(1).to(rollout.completion_mask.dtype)
        return rollout, batch

    def optimize(self, rollout: Rollout, advantages: torch.Tensor, shards: list[slice] | None = None) -> dict[str, float]:
        """``num_iterations`` optimizer updates on this process's rows of one step; returns the loss statistics.

        ``advantages`` [b] are this process's rows; ``shards`` (default: one) its accumulation
        steps, each one forward/backward (or several, of ``micro_batch_size``). The loss is
        normalised by the whole step's sequences and tokens, over all processes, so the shards'
        losses sum to the step's and the gradients are summed, not averaged.

        An update whose loss or gradient norm is NaN or inf is skipped, scheduler included, as
        with a mixed-precision overflow: one bad batch must not write NaN into every parameter.
        ``nonfinite_skipped`` counts the skipped updates and ``nonfinite_streak`` the run of them.
        """
        cfg, acc = self.cfg, self.accelerator
        b_local = rollout.completion_ids.shape[0]
        b = b_local * acc.num_processes
        mb = cfg.micro_batch_size or b_local
        slices = [slice(s, min(s + mb, sh.stop)) for sh in (shards or [slice(0, b_local)]) for s in range(sh.start, sh.stop, mb)]
        n_tokens = int(dist.sum_over_processes(acc, {"n": float(rollout.completion_mask.sum())})["n"])

        def logps(model: Any, sl: slice, entropy: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:
            return self.logprobs(model, rollout, sl, with_entropy=entropy)

        policy = self.model
        with torch.no_grad():
            # On-policy (mu = 1) the old policy *is* the current one: ratio = exp(logp - logp.detach()) = 1,
            # so there is nothing to recompute. Off-policy, the old log-probs are taken once, before any update.
            old = torch.cat([logps(policy, sl)[0] for sl in slices]) if cfg.num_iterations > 1 else None
            ref = self.reference_logprobs(rollout, slices) if cfg.beta > 0 else None
        totals: dict[str, float] = {"loss": 0.0, "approx_kl": 0.0, "clip_ratio/low_mean": 0.0, "clip_ratio/high_mean": 0.0,
                                    "clip_ratio/region_mean": 0.0, "kl": 0.0, "entropy": 0.0, "grad_norm": 0.0,
                                    "nonfinite_skipped": 0.0}
        if not self.model.training:  # transformers' train() walks every module and its kernel hooks: 2 ms a call on the tiny model
            self.model.train()
        for it in range(cfg.num_iterations):
            finite_loss = True
            for sl in slices:
                logp, entropy = logps(policy, sl, entropy=it == 0)
                out = policy_loss(
                    logp, old[sl] if old is not None else logp.detach(), advantages[sl], rollout.completion_mask[sl],
                    loss_type=cfg.loss_type, epsilon=cfg.epsilon, epsilon_high=cfg.epsilon_high, beta=cfg.beta,
                    importance_sampling_level=cfg.importance_sampling_level, group_size=cfg.num_generations,
                    ref_logp=ref[sl] if ref is not None else None, max_completion_length=cfg.max_completion_length,
                    num_sequences=b, num_tokens=n_tokens, bias_correction_kl=cfg.use_bias_correction_kl,
                )
                finite_loss = finite_loss and bool(torch.isfinite(out.loss.detach()))
                acc.backward(out.loss)
                # Token-weighted means over the whole batch and all iterations.
                w = float(rollout.completion_mask[sl].sum()) / max(n_tokens, 1) / cfg.num_iterations
                totals["loss"] += float(out.loss.detach()) / cfg.num_iterations
                totals["approx_kl"] += out.approx_kl * w
                totals["clip_ratio/low_mean"] += out.clip_low * w
                totals["clip_ratio/high_mean"] += out.clip_high * w
                totals["clip_ratio/region_mean"] += out.clip_region * w
                totals["kl"] += (out.kl or 0.0) * w
                if entropy is not None:
                    m = rollout.completion_mask[sl].float()
                    totals["entropy"] += float((entropy * m).sum()) / max(n_tokens, 1)
            if not self.sharded:
                dist.all_reduce_gradients(acc, self.trainable)
            finite_loss = not dist.any_process(acc, not finite_loss)
            max_norm = cfg.max_grad_norm if cfg.max_grad_norm > 0 else float("inf")
            grad_norm = None
            if finite_loss:
                grad_norm = fsdp.clip_grad_norm(self.trainable, max_norm) if self.sharded else acc.clip_grad_norm_(self.model.parameters(), max_norm)
            grad_norm = float("nan") if grad_norm is None else float(grad_norm)
            totals["grad_norm"] += grad_norm / cfg.num_iterations
            if finite_loss and math.isfinite(grad_norm):
                self.optimizer.step()
                self.scheduler.step()
                self.nonfinite_streak = 0
            else:
                totals["nonfinite_skipped"] += 1
                self.nonfinite_streak += 1
            self.optimizer.zero_grad(set_to_none=True)
        # Each process summed its rows' shares of the step's token means; the step's are their sums.
        shared = {k: totals.pop(k) for k in ("loss", "approx_kl", "clip_ratio/low_mean", "clip_ratio/high_mean",
                                              "clip_ratio/region_mean", "kl", "entropy")}
        totals.update(dist.sum_over_processes(acc, shared))
        if cfg.beta == 0:
            del totals["kl"]
        return totals

    def logprobs(self, model: Any, rollout: Rollout, sl: slice, with_entropy: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Per-token log-probs [b, T] (and entropies) of rows ``sl`` of the rollout under ``model``."""
        def score() -> tuple[torch.Tensor, torch.Tensor | None]:
            with self._autocast():
                # The attention covers an episode's environment tokens too; the loss, KL and entropy take completion_mask alone.
                return token_logprobs(model, rollout.prompt_ids[sl], rollout.prompt_mask[sl], rollout.completion_ids[sl],
                                      rollout.attend_mask[sl], temperature=self.cfg.temperature, with_entropy=with_entropy,
                                      chunk_size=self.cfg.logprob_chunk_size, group_size=self.prompt_group_size, fast=self.fast)

        return fsdp.scoring(model, score) if self.sharded else score()

    @torch.no_grad()
    def reference_logprobs(self, rollout: Rollout, slices: list[slice]) -> torch.Tensor:
        """Log-probs [B, T] under the reference: the frozen copy, or under LoRA the base model (adapter off, eval mode, as the copy)."""
        if self.ref_model is not None:
            return torch.cat([self.logprobs(self.ref_model, rollout, sl)[0] for sl in slices])
        policy = self.accelerator.unwrap_model(self.model)
        was_training = policy.training
        policy.eval()
        try:
            with policy.disable_adapter():
                return torch.cat([self.logprobs(policy, rollout, sl)[0] for sl in slices])
        finally:
            policy.train(was_training)

    def step_metrics(self, rollout: Rollout, batch: dict[str, Any], losses: dict[str, float], step_time: float) -> dict[str, Any]:
        """The per-step row of metrics.jsonl (names as TRL's where the concept is the same), over the whole step."""
        g = self.cfg.num_generations
        rewards = batch["rewards"]
        _, group_std = group_stats(rewards, g, unbiased_std=self.cfg.unbiased_std)
        zero_std = (group_std.view(-1, g)[:, 0] == 0).float()
        lengths = batch["lengths"]  # before mask_truncated_completions, so they describe what was sampled
        row: dict[str, Any] = {"step": self.step, "completions_sampled": self.completions_sampled, "num_tokens": self.num_tokens,
                               "reward": float(rewards.mean()), "reward_std": float(group_std.view(-1, g)[:, 0].mean())}
        if self.has_answers:
            row.update(accuracy=float(batch["correct"].mean()),
                       frac_pos_adv_incorrect=frac_pos_adv_incorrect(batch["advantages"], batch["correct"]))
        if "episode_stats" in batch:
            means = batch["episode_stats"].mean(dim=0).tolist()
            row.update({"turns/mean": means[0], "tool_calls/mean": means[1], "tool_errors/mean": means[2]})
        for name, values in batch["per_func"].items():
            v = torch.tensor([x for x in values if x is not None], dtype=torch.float32)
            row[f"rewards/{name}/mean"] = float(v.mean()) if len(v) else None
            row[f"rewards/{name}/std"] = float(v.std(unbiased=False)) if len(v) else None
        row.update({
            "frac_reward_zero_std": float(zero_std.mean()),
            "completions/mean_length": float(lengths.mean()),
            "completions/min_length": float(lengths.min()),
            "completions/max_length": float(lengths.max()),
            "completions/clipped_ratio": float(batch["clipped"].float().mean()),
            **batch["sampling_stats"],
            **losses,
            "learning_rate": float(self.scheduler.get_last_lr()[0]),
            "step_time": step_time,
            "memory/peak_mb": dist.max_over_processes(self.accelerator, peak_memory_mb(self.accelerator.device)),
        })
        return row

    def completion_rows(self, batch: dict[str, Any], rollout: Rollout, n: int) -> list[dict[str, Any]]:
        """``n`` completions of this process's batch, two per group from the first groups (so several prompts show, each beside a
        sibling to compare its advantage with), with their prompt, answer, rewards and advantage."""
        g = self.cfg.num_generations
        groups = len(rollout.texts) // g
        per_group = max(1, min(g, -(-n // max(1, min(groups, n // 2)))))  # ceil(n / groups shown)
        picked = [k * g + j for k in range(groups) for j in range(per_group)][:n]
        rows = []
        for i in picked:
            row = {"step": self.step, "prompt": batch["prompts"][i], "completion": rollout.texts[i]}
            if "turns" in batch:  # an episode: the whole transcript, and its turns marked model or environment
                row.update(completion="".join(t["text"] for t in batch["turns"][i]), turns=batch["turns"][i])
            if self.has_answers:
                row["answer"] = batch["columns"]["answer"][i]
            row.update({f"rewards/{k}": v[i] for k, v in batch["per_func"].items()})
            row.update(reward=float(batch["rewards"][i]), advantage=float(batch["advantages"][i]))
            if self.has_answers:
                row["correct"] = bool(batch["correct"][i])
            rows.append(row)
        return rows

    def log_completions(self, batch: dict[str, Any], rollout: Rollout) -> None:
        rows = self.completion_rows(batch, rollout, self.cfg.num_completions_to_log)
        for row in rows:
            self.completions_log.write(row)
        self.tracker.log_completions(rows, step=self.step)

    def print_completions(self, batch: dict[str, Any], rollout: Rollout) -> None:
        """log_completions (TRL's console table): one line per completion, its prompt as the model saw it."""
        rows = self.completion_rows(batch, rollout, self.cfg.num_completions_to_print or len(rollout.texts))
        self.log(f"completions at step {self.step}:")
        for row in rows:
            prompt = render_prompts(self.tokenizer, [row["prompt"]], self.cfg.chat_template_kwargs)[0]
            rewards = " ".join(f"{k[len('rewards/'):]}={v:.3g}" for k, v in row.items() if k.startswith("rewards/") and v is not None)
            self.log(f"  {prompt!r} -> {row['completion']!r}  {rewards}  advantage={row['advantage']:+.3f}")

    def evaluate(self) -> dict[str, float]:
        """Held-out greedy scores. On the main process only (the others get {}), unless an engine shards the model."""
        if not (self.is_main or self.sharded):
            return {}
        with self._generation_view() as policy, self._autocast():
            if self.env is not None:
                return self.evaluate_episodes(policy) if self.is_main else {}
            scores = evaluate(policy, self.tokenizer, self.eval_rows, max_completion_length=self.cfg.max_completion_length, rewards=self.rewards,
                              chat_template_kwargs=self.cfg.chat_template_kwargs, min_new_tokens=self.cfg.min_completion_length)
        return scores if self.is_main else {}

    def evaluate_episodes(self, policy: Any, batch_size: int = 256) -> dict[str, float]:
        """Held-out greedy episodes: accuracy (the last turn against the answer), the mean episode reward and the turn and tool counts."""
        correct, reward, counts = 0.0, 0.0, torch.zeros(3)
        scored: dict[str, list[float]] = {name: [] for name in self.rewards.names}
        rows = self.eval_rows
        for start in range(0, len(rows), batch_size):
            chunk = rows[start:start + batch_size]
            episodes = self.episodes(policy, chunk, greedy=True)
            prompts = [r["prompt"] for r in chunk]
            columns = {k: [r[k] for r in chunk] for k in chunk[0] if k != "prompt"}
            total, values = self.episode_rewards(episodes, prompts, columns, {"step": -1})
            reward += float(total.nansum())
            for name in scored:
                scored[name] += [v for v in values[name] if v is not None]
            counts += self._episode_counts(episodes).sum(dim=0)
            if self.has_answers:
                correct += sum(is_correct(t, r["answer"]) for t, r in zip(episodes.rollout.texts, chunk))
        n = len(rows)
        out = {"accuracy": correct / n} if self.has_answers else {}
        means = (counts / n).tolist()
        out.update({"reward_mean": reward / n, "turns/mean": means[0], "tool_calls/mean": means[1], "tool_errors/mean": means[2]})
        out.update({f"rewards/{name}/mean": sum(v) / len(v) if v else None for name, v in scored.items()})
        return out

    # ------------------------------------------------------------------------------- loop ----
    def train(self) -> dict[str, Any]:
        cfg = self.cfg
        start = time.time()
        plan = (f"{cfg.prompts_per_step} prompts x {cfg.num_generations} completions on {self.accelerator.num_processes} process(es) "
                f"-> {self.output_dir}")
        if self.resume_from is not None:
            self._restore()
            if self.finished and (self.output_dir / "summary.json").is_file():  # else the run stopped before its final outputs
                spent = 0 < cfg.max_completions <= self.completions_sampled
                where = (f"{self.completions_sampled} completions, max_completions {cfg.max_completions}" if spent
                         else f"step {self.step}, max_steps {cfg.max_steps}")
                self.log(f"Nothing to do: {self.resume_from} is the end of the run ({where}); raise max_steps or max_completions "
                         "to train it further")
                return json.loads((self.output_dir / "summary.json").read_text()) if self.is_main else {}
            if self.is_main:  # the rows after the checkpoint are produced again
                self.metrics.truncate_after(self.step)
                self.completions_log.truncate_after(self.step)
            # initial_eval, from the checkpoint, is what the run measured before its first step: it is not measured again.
            self.log(f"Resumed from {self.resume_from}: continuing from step {self.step} to step {cfg.max_steps}, {plan}")
        elif cfg.evaluates:
            self.initial_eval = self.evaluate()
            if self.is_main:  # the others' evaluate() is empty
                self.log(f"Initial held-out {self.scores_text(self.initial_eval)} on {len(self.eval_rows)} prompts; "
                         f"training {cfg.max_steps} steps of {plan}")
        else:
            self.log(f"No held-out evaluation (eval_strategy no); training {cfg.max_steps} steps of {plan}")
        if self.is_main:
            self.tracker = start_tracker(cfg.report_to, self.output_dir, self.run_config(),
                                         resume_step=self.step if self.resume_from is not None else None)
        last_eval = dict(self.initial_eval or {})
        bar = tqdm(total=cfg.max_steps, initial=self.step, desc="grpo", unit="step", dynamic_ncols=True, disable=not self.is_main)
        try:
            with StopSignals() as stop:
                while not self.finished:
                    last_eval = self._train_step(last_eval, bar)
                    # Read once: a signal arriving during the save below waits for the next step. Any process's
                    # signal stops them all at the same step.
                    signum = int(dist.max_over_processes(self.accelerator, float(stop.requested or 0))) or None
                    # The last step is saved too, so that --resume with a larger max_steps trains the run further.
                    if signum is not None or (cfg.save_steps and (self.step % cfg.save_steps == 0 or self.finished)):
                        checkpoint = self._checkpoint()
                        if signum is not None:
                            raise TrainingInterrupted(signum, self.step, checkpoint)
        finally:
            bar.close()  # so an error message starts on a line of its own
        return self._finish(time.time() - start)

    @property
    def finished(self) -> bool:
        """max_steps done, or the budget of max_completions sampled."""
        budget = self.cfg.max_completions
        return self.step >= self.cfg.max_steps or (budget > 0 and self.completions_sampled >= budget)

    def _train_step(self, last_eval: dict[str, float], bar: Any) -> dict[str, float]:
        """One generation step and its updates, metrics and logs; returns the latest held-out scores."""
        cfg = self.cfg
        t0 = time.time()
        if self.accelerator.device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(self.accelerator.device)  # so memory/peak_mb is this step's
        epoch_before = self.prompts_consumed // len(self.train_rows)
        rollout, batch = self.generate_and_score()
        losses = self.optimize(rollout, batch["advantages"][batch["local"]].to(rollout.completion_ids.device), batch["shards"])
        self.step += 1
        self.num_tokens += int(batch["num_tokens"])
        row = self.step_metrics(rollout, batch, losses, time.time() - t0)
        evaluated = cfg.evaluates and (self.finished or self._eval_point(epoch_before))
        if evaluated:
            last_eval = self.evaluate()
            row.update({f"eval/{k}": v for k, v in last_eval.items()})
        self._unlogged.append(row)
        if self.step % cfg.logging_steps == 0 or evaluated or (cfg.save_steps and self.step % cfg.save_steps == 0):
            self.write_metrics()
            if cfg.log_completions and self.is_main:
                self.print_completions(batch, rollout)
        if self.is_main and cfg.log_completions_steps and (self.step % cfg.log_completions_steps == 0 or self.step == 1 or self.finished):
            self.log_completions(batch, rollout)  # the main process's rows: the step's first shard
        if self.nonfinite_streak >= cfg.max_nonfinite_steps:
            # No checkpoint of this state: the last one written is the one to go back to.
            where = last_checkpoint_note(self.output_dir)
            raise NonFiniteLossError(
                f"max_nonfinite_steps: {self.nonfinite_streak} optimizer updates in a row (through step {self.step}) had a NaN or inf "
                f"loss or gradient and were skipped, so the run stopped; {where}. Lower learning_rate, use dtype float32, "
                "or raise max_nonfinite_steps")
        bar.update(1)
        if not cfg.evaluates:
            bar.set_postfix(reward=f"{row['reward']:.3f}")
        elif self.has_answers:
            bar.set_postfix(reward=f"{row['reward']:.3f}", acc=f"{row['accuracy']:.2f}", eval_acc=f"{last_eval.get('accuracy', 0.0):.2f}")
        else:
            bar.set_postfix(reward=f"{row['reward']:.3f}", eval_reward=f"{last_eval.get('reward_mean', 0.0):.3f}")
        return last_eval

    def _eval_point(self, epoch_before: int) -> bool:
        """Whether eval_strategy evaluates after this step: every eval_interval() steps, or when the step finished an epoch."""
        if self.cfg.eval_strategy == "steps":
            return self.step % self.cfg.eval_interval() == 0
        if self.cfg.eval_strategy == "epoch":
            return self.prompts_consumed // len(self.train_rows) > epoch_before
        return False

    def write_metrics(self) -> None:
        """Write the steps since the last row as one row of metrics.jsonl (and the tracker): each metric's mean over them,
        the counters and held-out scores as they stand at the last one, and memory's peak."""
        rows, self._unlogged = self._unlogged, []
        if not rows or not self.is_main:
            return
        row = dict(rows[-1])
        for key in row:
            values = [r[key] for r in rows if isinstance(r.get(key), (int, float))]
            if key in ("step", "completions_sampled", "num_tokens") or key.startswith("eval/") or len(values) < 2:
                continue
            row[key] = max(values) if key == "memory/peak_mb" else sum(values) / len(values)
        self.metrics.write(row)
        self.tracker.log(row, step=self.step)

    @property
    def headline_metric(self) -> str:
        """The held-out score the logs lead with: the user's own rewards' weighted sum (``reward_mean``) where the run optimises
        reward functions the user chose, else exact-match accuracy where the data has answers, else the mean reward."""
        return "accuracy" if self.has_answers and not self.own_rewards else "reward_mean"

    def scores_text(self, scores: Mapping[str, Any]) -> str:
        """Held-out scores as the first log line gives them, what the run optimises first: the headline metric for a built-in
        task or the default reward; each of the user's rewards, then exact-match accuracy, otherwise."""
        if not self.own_rewards:
            return f"{self.headline_metric.removesuffix('_mean')} {_fmt(scores.get(self.headline_metric))}"
        text = "rewards " + ", ".join(f"{name} {_fmt(scores.get(f'rewards/{name}/mean'))}" for name in self.rewards.names)
        return text + (f"; accuracy (exact match) {_fmt(scores.get('accuracy'))}" if self.has_answers else "")

    def _finish(self, wall_seconds: float) -> dict[str, Any]:
        """Save final/, summary.json and the plot, and end the tracker's run (main process; the others return {})."""
        # Sharded parameters are assembled on the main process (a collective: every process calls it).
        state_dict = fsdp.full_state_dict(self.model) if self.sharded else None
        summary = self._write_final(wall_seconds, state_dict) if self.is_main else {}
        self.accelerator.wait_for_everyone()
        self.tracker.finish()
        return summary

    def _write_final(self, wall_seconds: float, state_dict: dict[str, torch.Tensor] | None) -> dict[str, Any]:
        cfg = self.cfg
        rows = read_jsonl(self.output_dir / "metrics.jsonl")
        final_eval = next((
            {k[len("eval/"):]: v for k, v in r.items() if k.startswith("eval/")} for r in reversed(rows) if any(k.startswith("eval/") for k in r)
        ), None) or (self.evaluate() if cfg.evaluates else None)
        policy = self.accelerator.unwrap_model(self.model)
        if cfg.use_peft and cfg.merge_adapter_on_save:
            # Training is over, so the adapter can be folded into the base weights in place (no copy):
            # final/ is then a plain model, as without LoRA.
            policy = policy.merge_and_unload()
        policy.save_pretrained(self.output_dir / "final", state_dict=state_dict)
        self.tokenizer.save_pretrained(self.output_dir / "final")
        summary = {
            "initial_eval": self.initial_eval, "final_eval": final_eval, "steps": self.step,
            "completions_sampled": self.completions_sampled, "num_tokens": self.num_tokens,
            "wall_seconds": round(wall_seconds, 2), "num_eval_prompts": len(self.eval_rows),
            "model": self.model_path, "rewards": self.rewards.names, "data": self.data_name, "headline": self.headline_metric,
            "config": self.run_config(),
        }
        write_json(self.output_dir / "summary.json", summary)
        plot_training_curves(rows, self.output_dir / "training_curves.png", initial_eval=self.initial_eval,
                             title=f"GRPO on {self.data_name}, seed {cfg.seed}", rewards_first=self.own_rewards)
        done = f"{self.step} steps, {self.completions_sampled} completions, {wall_seconds:.0f} s. Outputs in {self.output_dir}/"
        if self.initial_eval is None or final_eval is None:
            first, last = (rows[0], rows[-1]) if rows else ({}, {})
            batch = ", ".join(f"{name} {_fmt(first.get(f'rewards/{name}/mean'))} -> {_fmt(last.get(f'rewards/{name}/mean'))}"
                              for name in self.rewards.names) or f"reward {_fmt(first.get('reward'))} -> {_fmt(last.get('reward'))}"
            self.log(f"No held-out evaluation (eval_strategy no; set eval_strategy or num_eval_prompts for one); training batch "
                     f"{batch} (first -> last metrics row); {done}")
            return summary
        n = len(self.eval_rows)
        optimised = ", ".join(f"{name} {_fmt(self.initial_eval.get(f'rewards/{name}/mean'))} -> {_fmt(final_eval.get(f'rewards/{name}/mean'))}"
                              for name in self.rewards.names)
        if not self.rewards.names:  # an environment's own reward, with no reward function beside it
            optimised = f"environment {_fmt(self.initial_eval.get('reward_mean'))} -> {_fmt(final_eval.get('reward_mean'))}"
        for key in ("turns/mean", "tool_calls/mean"):  # an episode's length and tool use, where episodes ran
            if key in final_eval:
                optimised += f", {key.removesuffix('/mean').replace('_', ' ')} {_fmt(self.initial_eval.get(key))} -> {_fmt(final_eval[key])}"
        before, after = self.initial_eval.get("accuracy"), final_eval.get("accuracy")
        # Accuracy's gain in points, and for a small evaluation how noisy the figure is.
        gain = (f"{100 * (after - before):+.1f} pp, " + (f"SE {math.sqrt(after * (1 - after) / n):.3f}, " if n < 100 else "")
                if self.has_answers else "")
        if self.own_rewards:  # the user's rewards first, each before and after; exact-match accuracy after them
            accuracy = (f"; accuracy (exact match) {before:.3f} -> {after:.3f} ({gain}{n} prompts, greedy)" if self.has_answers
                        else f" ({n} prompts, greedy)")
            self.log(f"Held-out rewards {optimised}{accuracy}; {done}")
            return summary
        metric = self.headline_metric
        before, after = self.initial_eval[metric], final_eval[metric]
        self.log(f"Held-out {metric.removesuffix('_mean')}: initial {before:.3f} -> final {after:.3f} "
                 f"({gain if metric == 'accuracy' else ''}{n} prompts, greedy); rewards {optimised}; {done}")
        return summary
