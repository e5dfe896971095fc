"""Model and data preparation for an LM run: the train/test splits, the default reward functions and environment, the policy
model and tokenizer (the built-in one warm-started, a fetched or GGUF one resolved), the checks of the prompts, the chat
template's tools and the processes, and the choice of forward.

Every function here runs before the output directory is touched, so a refusal leaves nothing behind.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from datasets import Dataset, DatasetDict
from transformers import PreTrainedModel, PreTrainedTokenizerBase

from grpo_lm.errors import ConfigError
from grpo_lm.lm import fast_weights
from grpo_lm.lm.chat import adds_special_tokens, check_chat_template, check_chat_tools, end_of_turn_token_id, is_conversational, render_prompts
from grpo_lm.lm.episodes import ChatEpisodes
from grpo_lm.lm.generation import generate_keywords, stop_token_ids
from grpo_lm.lm.models import load_model_and_tokenizer, load_tokenizer, ready_tokenizer, resolve_model_path
from grpo_lm.lm.reward_models import check_reward_templates
from grpo_lm.lm.scoring import RewardSet
from grpo_lm.lm.tasks import builtin_task_data, get_task, has_answers, load_user_data, prepare_splits
from grpo_lm.lm.tiny_model import BUILTIN_TINY


def load_data(cfg: Any, train_dataset: Dataset | None = None, eval_dataset: Dataset | None = None, *,
              hold_out: bool = True) -> tuple[DatasetDict, str]:
    """Train/test splits (the API's datasets, else the config's dataset or task), and a key naming that data. Without
    ``hold_out`` (a run that never evaluates) data without a test split is not split: it all trains, as in TRL."""
    eval_fraction = cfg.eval_fraction if hold_out else 0.0
    if train_dataset is not None:
        if cfg.dataset_name:
            raise ConfigError("train_dataset: also given dataset_name; give the data once")
        data = prepare_splits(train_dataset, eval_dataset, name="train_dataset", prompt_column=cfg.prompt_column,
                              answer_column=cfg.answer_column, eval_fraction=eval_fraction, seed=cfg.seed, option="train_dataset")
        # datasets fingerprints a table by its content (and a split by its input and arguments): the built-in model's cache key.
        return data, f"dataset-fingerprint:{data['train']._fingerprint}"
    if eval_dataset is not None:
        raise ConfigError("eval_dataset: given without train_dataset; pass train_dataset too")
    if cfg.dataset_name:
        data = load_user_data(cfg.dataset_name, prompt_column=cfg.prompt_column, answer_column=cfg.answer_column,
                              train_split=cfg.dataset_train_split, test_split=cfg.dataset_test_split,
                              eval_fraction=eval_fraction, seed=cfg.seed)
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
        stop_at_end_of_turn(model, tokenizer)
    if getattr(cfg, "disable_dropout", False):  # training's option; before the reference is copied from the policy
        disable_dropout(model)
    return model, tokenizer, path


def disable_dropout(model: torch.nn.Module) -> None:
    """TRL's ``disable_dropout``: every ``torch.nn.Dropout`` module's p set to 0. As in TRL, a dropout that a model applies
    functionally from its config (Llama's ``attention_dropout``) is left as it is; it is 0 in the models trained here."""
    for module in model.modules():
        if isinstance(module, torch.nn.Dropout):
            module.p = 0.0


def stop_at_end_of_turn(model: Any, tokenizer: PreTrainedTokenizerBase) -> None:
    """For conversational data the chat template's end-of-turn token (:func:`grpo_lm.lm.chat.end_of_turn_token_id`) ends a
    completion too: as TRL 1.20 does, it is appended to ``model.generation_config.eos_token_id`` where it is not there, so
    the saved model lists it as TRL's does, and :func:`grpo_lm.lm.generation.eos_token_ids` reads it from there."""
    end_of_turn = end_of_turn_token_id(tokenizer)
    config = model.generation_config
    if end_of_turn is not None and end_of_turn not in stop_token_ids(None, config.eos_token_id):
        config.eos_token_id = stop_token_ids(None, config.eos_token_id, end_of_turn)


def check_prompt_lengths(model: Any, tokenizer: Any, data: DatasetDict, max_prompt_length: int | None, max_completion_length: int,
                         chat_template_kwargs: Mapping[str, Any] | None = None, length_option: str = "max_completion_length") -> None:
    """Refuse, before any training, a prompt longer than max_prompt_length tokens (after the chat template; None: no cap),
    or one whose completion would run past the model's context (positions it was never trained on, or an
    index error in a model with learned position embeddings). ``length_option`` names what ``max_completion_length`` is
    (an episode's is its transcript's, ``max_transcript_length``)."""
    context = getattr(model.config, "max_position_embeddings", None)
    for split in ("train", "test"):
        if not len(data[split]):  # no held-out split: a run without evaluation trains on all its data
            continue
        rows = list(data[split]["prompt"])
        prompts = render_prompts(tokenizer, rows, chat_template_kwargs)
        # verbose=False: the tokenizer's own warning about long inputs would be a second, vaguer message. A BOS counts, as sampled.
        lengths = [len(ids) for ids in tokenizer(prompts, add_special_tokens=adds_special_tokens(rows), verbose=False)["input_ids"]]
        longest = max(lengths)
        i = lengths.index(longest)
        if max_prompt_length is not None and longest > max_prompt_length:
            raise ConfigError(f"max_prompt_length: {split} row {i} has a {longest}-token prompt; raise max_prompt_length or shorten it")
        if context is not None and longest + max_completion_length > context:
            raise ConfigError(f"{length_option}: {split} row {i} has a {longest}-token prompt, which with {max_completion_length} "
                              f"completion tokens passes the model's {context}-token context; shorten the prompt or lower {length_option}")


def check_parallel_layout(cfg: Any, num_processes: int, sharded: bool) -> int:
    """A generation round's shards (processes x steps_per_generation), refused where the prompts do not split evenly into them,
    where an option needs a single process, or LoRA under FSDP2 (``sharded``)."""
    num_shards = num_processes * cfg.steps_per_generation
    if cfg.prompts_per_step % num_shards:
        steps = (f"{cfg.gradient_accumulation_steps} accumulation steps" if cfg.parts_per_round == 1
                 else f"{cfg.steps_per_generation} steps_per_generation")
        raise ConfigError(f"prompts_per_step: {cfg.prompts_per_step} prompts do not split evenly into {num_processes} processes "
                          f"x {steps}; make it a multiple of {num_shards}")
    if cfg.dynamic_sampling and num_processes > 1:
        raise ConfigError("dynamic_sampling: refills the whole batch in rounds on one process; run it with a single process")
    if sharded and cfg.use_peft:
        raise ConfigError("use_peft: LoRA under fsdp is not implemented; shard the full model (use_peft: false), "
                          "or train the adapter with plain data parallel (no fsdp)")
    return num_shards


def check_episodes_and_prompts(cfg: Any, model: Any, tokenizer: Any, model_path: str, data: DatasetDict, *, episodes: bool,
                               env_tools: list[dict[str, Any]] | None, rewards: RewardSet | None = None) -> ChatEpisodes | None:
    """The chat rendering of conversational episodes (None otherwise), and the prompt-length checks, before anything is
    written. The template is probed with the environment's tools: it must render them, call them in a format implemented
    here, and extend a conversation token for token. ``rewards``' reward models must render the prompts too
    (:func:`grpo_lm.lm.reward_models.check_reward_templates`)."""
    if rewards is not None:
        check_reward_templates(rewards, data["train"][0]["prompt"])
    chat = None
    if episodes and is_conversational(data["train"][0]["prompt"]):
        tool_format = check_chat_tools(tokenizer, model_path, env_tools, cfg.chat_template_kwargs)
        chat = ChatEpisodes(model_path, env_tools, tool_format, dict(cfg.chat_template_kwargs or {}))
    length_option = "max_transcript_length" if episodes else "max_completion_length"  # what follows the prompt
    # Every prompt is rendered with the tools' schemas, which count towards its length.
    check_prompt_lengths(model, tokenizer, data, cfg.max_prompt_length, getattr(cfg, length_option),
                         {**(cfg.chat_template_kwargs or {}), "tools": env_tools} if chat and env_tools else cfg.chat_template_kwargs,
                         length_option=length_option)
    return chat


def forward_reason(cfg: Any, model: Any, sharded: bool) -> str | None:
    """Why sampling and scoring cannot run through fast_decoder, or None when they do (``fast_decoder`` on, and a model it covers)."""
    return ("fast_decoder is off" if not cfg.fast_decoder else "gradient_checkpointing" if cfg.gradient_checkpointing
            else "fsdp: its layers must gather their parameters in their own forwards" if sharded
            else fast_weights.unsupported_reason(model))


def sampling_reason(cfg: Any, model: Any) -> str | None:
    """Why sampling runs on the model's ``generate`` although the forward runs on fast_decoder (None: it does not): a
    ``generation_kwargs`` key, or a field of the checkpoint's generation config, that fast_decoder does not apply exactly
    (:func:`grpo_lm.lm.fast_weights.generation_reason`). Held-out evaluation is greedy, which needs no more than sampling."""
    keywords = generate_keywords(greedy=False, temperature=cfg.temperature, top_p=cfg.top_p, top_k=cfg.top_k,
                                 repetition_penalty=cfg.repetition_penalty, min_p=cfg.min_p, generation_kwargs=cfg.generation_kwargs)
    return fast_weights.generation_reason(model.generation_config, keywords)


def choose_forward(cfg: Any, model: Any, sharded: bool, log: Any) -> tuple[bool, bool]:
    """Whether the forward (scoring) and the sampling run on fast_decoder; the log says which runs, and why not."""
    reason = forward_reason(cfg, model, sharded)
    log("forward: grpo_lm fast_decoder" if reason is None else f"forward: the model's own ({reason})")
    sampling = sampling_reason(cfg, model) if reason is None else None
    if sampling is not None:  # scoring stays on fast_decoder
        log(f"sampling: the model's generate ({sampling})")
    return reason is None, reason is None and sampling is None
