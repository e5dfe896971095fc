"""Reward models as reward functions: TRL 1.20's ``reward_funcs`` entries that are sequence-classification models (RLHF).

A reward model is an ``AutoModelForSequenceClassification`` with one label; a completion's reward is that label's logit at
the last token of prompt + completion. A ``reward_funcs`` entry is one when it is a loaded ``PreTrainedModel``, a local
directory that ``save_pretrained`` wrote (a ``config.json`` in it), or a hub id (``org/name``, not a local path), loaded
with ``from_pretrained``. :class:`RewardModel` wraps it in the reward-function contract, so the reward set combines it with
functions under ``reward_weights`` and logs it under its name, as any function.

As TRL 1.20 (``GRPOTrainer.__init__`` and ``_calculate_rewards``):

- the text scored: a conversational prompt's messages followed by the completion's, rendered by the reward tokenizer's chat
  template (with ``chat_template_kwargs``, no generation prompt); a plain prompt and its completion concatenated;
- tokenised right-padded with ``add_special_tokens=False``, and scored as ``logits[:, 0]`` under ``torch.inference_mode()``;
- the tokenizer: the entry of ``reward_processing_classes``, else the one saved beside the model (``AutoTokenizer`` on the
  config's ``_name_or_path``); EOS pads where it has no pad token, the model's ``pad_token_id`` is set to the tokenizer's (the
  model pools the last non-pad token), and its KV cache is off;
- the name its metrics are logged under: the last part of ``config._name_or_path``; the dtype is the policy's (``dtype``).

Departures, on purpose:

- It scores in batches of ``micro_batch_size`` rows (0, the default: all of a process's rows in one forward, as TRL), so the
  memory knob of the policy's forwards bounds the reward model's too. Right padding keeps a row's score independent of its
  batch: a causal model's last real token never attends to the padding after it.
- Refused in one line, before anything is written, where TRL would train on noise or fail later: a model with
  ``num_labels`` other than 1 (TRL passes ``num_labels=1`` to ``from_pretrained``, which gives a base LM a random head); a
  checkpoint without the head's weights (a causal LM's, say); a model with no tokenizer; a tokenizer given for a reward
  function (TRL ignores it); for conversational prompts, a tokenizer with no chat template (:func:`check_reward_templates`,
  once the data is known; TRL fails at the first step). Weights load from safetensors only, as the policy's (:mod:`grpo_lm.lm.models`).
- It is frozen (``eval()``, no gradients) and moved to the run's device, but not wrapped by accelerate: under data parallel
  or ``fsdp`` each process holds a whole copy and scores its own rows.
- It is called as a reward function is (:mod:`grpo_lm.lm.scoring`): in a worker thread, under ``reward_timeout`` (ours, TRL
  has none), so a forward that runs past it stops the run in one line naming the model.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from huggingface_hub import try_to_load_from_cache
from transformers import AutoModelForSequenceClassification, AutoTokenizer, PreTrainedModel, PreTrainedTokenizerBase

from grpo_lm.errors import ConfigError
from grpo_lm.lm.chat import is_conversational
from grpo_lm.lm.models import DTYPES, hub_reachable
from grpo_lm.lm.scoring import RewardSet
from reward_fns import REWARD_FUNCS

HUB_ID = re.compile(r"[A-Za-z0-9][\w.-]*/[\w.-]+")
"""A hub id's shape, ``org/name``; a local path that does not exist and has this shape is looked for on the hub."""


@dataclass(frozen=True)
class RewardModelOptions:
    """How reward models are loaded and run: the run's device, the policy's dtype, ``trust_remote_code``, rows per forward
    (``micro_batch_size``; 0 is all at once) and the chat template's keywords."""

    device: torch.device | str = "cpu"
    dtype: str = "float32"
    trust_remote_code: bool = False
    batch_size: int = 0
    chat_template_kwargs: Mapping[str, Any] = field(default_factory=dict)


def accepted(names: Sequence[str] | None = None) -> str:
    """What a ``reward_funcs`` entry may be, for the messages that refuse one."""
    known = ", ".join(sorted(REWARD_FUNCS) if names is None else names)
    return (f"accepted: a registered reward function ({known}), module:function, path/to/file.py:function, or a reward model: "
            "a directory that save_pretrained wrote (with config.json) or a hub id (org/name)")


def model_location(spec: str) -> str | None:
    """The local directory or hub id of a ``reward_funcs`` string that names a reward model, None for a reward function's name
    or spec; a string that is neither is refused, with what is accepted.

    >>> model_location("exact_match") is None, model_location("reward_fns.shaping:length_penalty") is None
    (True, True)
    >>> model_location("OpenAssistant/reward-model-deberta-v3-large-v2")
    'OpenAssistant/reward-model-deberta-v3-large-v2'
    """
    path = Path(spec).expanduser()
    if path.is_dir():
        if (path / "config.json").is_file():
            return str(path)
        raise ConfigError(f"reward_funcs: '{spec}' is a directory with no config.json, so not a saved model; {accepted()}")
    if spec in REWARD_FUNCS or (":" in spec and not path.exists()):
        return None  # a registered name, or module:function / file.py:function (the registry refuses a bad one)
    if path.exists():
        raise ConfigError(f"reward_funcs: '{spec}' is a file, neither a reward function nor a model directory; {accepted()}")
    if HUB_ID.fullmatch(spec):
        return spec
    what = "no such model directory" if "/" in spec or spec.startswith((".", "~")) else "unknown reward function"
    raise ConfigError(f"reward_funcs: {what} '{spec}'; {accepted()}")


def reward_set(entries: Sequence[Any], weights: Sequence[float] | None = None, params: Mapping[str, dict[str, Any]] | None = None,
               processing_classes: Any = None, options: RewardModelOptions | None = None, timeout: float = 0.0) -> RewardSet:
    """The reward set of ``reward_funcs`` entries (:meth:`RewardSet.from_specs`), each reward model among them loaded with its
    entry of ``processing_classes`` (TRL's ``reward_processing_classes``: one tokenizer, or one per entry, None for a function)
    and run as ``options`` says; each call, a reward model's too, may run ``timeout`` seconds (``reward_timeout``)."""
    params = dict(params or {})
    tokenizers = _one_per_entry(processing_classes, len(entries))
    funcs: list[Any] = []
    for i, (entry, tokenizer) in enumerate(zip(entries, tokenizers)):
        location = model_location(entry) if isinstance(entry, str) else None
        if location is None and not isinstance(entry, PreTrainedModel):
            if tokenizer is not None:
                raise ConfigError(f"reward_processing_classes: entry {i} is a tokenizer for {entry if isinstance(entry, str) else 'a callable'}, "
                                  "which is a reward function, not a model; give None there")
            funcs.append(entry)
            continue
        if isinstance(entry, str) and entry in params:
            raise ConfigError(f"reward_kwargs: '{entry}' is a reward model, which takes no parameters")
        funcs.append(load_reward_model(location or entry, tokenizer, options or RewardModelOptions(), f"entry {i}"))
    return RewardSet.from_specs(funcs, weights, params, timeout)


def _one_per_entry(processing_classes: Any, n: int) -> list[Any]:
    """TRL's ``reward_processing_classes`` as one entry per reward function: None (each model's own), one tokenizer, or a list."""
    if processing_classes is None:
        return [None] * n
    given = list(processing_classes) if isinstance(processing_classes, (list, tuple)) else [processing_classes]
    if len(given) != n:
        raise ConfigError(f"reward_processing_classes: {len(given)} given for {n} reward functions; give one per entry of "
                          "reward_funcs, None for a function")
    return given


def check_reward_templates(rewards: RewardSet, prompt: Any) -> None:
    """Refuse, before anything is written, a reward model whose tokenizer has no chat template when the prompts (``prompt``: the
    first train prompt) are conversations, which it could not render: the run would stop at its first step."""
    if not is_conversational(prompt):
        return
    for fn in rewards.funcs:
        if isinstance(fn, RewardModel) and not getattr(fn.tokenizer, "chat_template", None):
            raise ConfigError(f"reward_processing_classes: the tokenizer of reward model '{fn.__name__}' has no chat template, so the "
                              "conversational prompts cannot be rendered for it; pass one with a chat template in "
                              "reward_processing_classes (or set its chat_template), or give the prompts as plain text")


class RewardModel:
    """A sequence-classification model with its tokenizer, called as a reward function:
    ``fn(prompts, completions, **columns) -> list[float]``, one score per completion."""

    def __init__(self, model: PreTrainedModel, tokenizer: PreTrainedTokenizerBase, name: str, options: RewardModelOptions) -> None:
        self.model, self.tokenizer, self.__name__, self.options = model, tokenizer, name, options

    def texts(self, prompts: Sequence[Any], completions: Sequence[Any]) -> list[str]:
        """What the model reads for each row: a conversation's messages through the chat template, or prompt + completion."""
        if not (prompts and is_conversational(prompts[0])):
            return [p + c for p, c in zip(prompts, completions)]
        if not getattr(self.tokenizer, "chat_template", None):
            raise ValueError(f"the tokenizer of reward model '{self.__name__}' has no chat template, so conversational prompts cannot "
                             "be rendered; pass one with a chat template in reward_processing_classes")
        # Rows read back from Arrow carry every key of any message (None where a message lacks it); templates test for keys.
        return [self.tokenizer.apply_chat_template([{k: v for k, v in m.items() if v is not None} for m in [*p, *c]], tokenize=False,
                                                   **self.options.chat_template_kwargs) for p, c in zip(prompts, completions)]

    @torch.inference_mode()
    def __call__(self, prompts: Sequence[Any], completions: Sequence[Any], **kwargs: Any) -> list[float]:
        texts = self.texts(prompts, completions)
        size = self.options.batch_size or len(texts)
        scores: list[float] = []
        for start in range(0, len(texts), max(size, 1)):
            batch = self.tokenizer(text=texts[start:start + size], return_tensors="pt", padding=True, padding_side="right",
                                   add_special_tokens=False).to(self.options.device)
            scores += self.model(**batch).logits[:, 0].float().tolist()  # [rows]: the one label's logit at the last real token
        return scores


def load_reward_model(entry: str | PreTrainedModel, tokenizer: PreTrainedTokenizerBase | None, options: RewardModelOptions,
                      where: str) -> RewardModel:
    """A reward model from a directory or hub id (``entry``: :func:`model_location`'s answer) or a loaded model, with its
    tokenizer (given, else the one saved beside it), frozen on ``options.device``; ``where`` names the entry in messages."""
    if isinstance(entry, str):
        local = _reachable(entry)
        if local is None:
            raise ConfigError(f"reward_funcs: could not load reward model '{entry}' (the hub cannot be reached from here and it is not "
                              f"in the local hub cache); {accepted()}")
        try:
            model, info = AutoModelForSequenceClassification.from_pretrained(
                local, dtype=DTYPES[options.dtype], trust_remote_code=options.trust_remote_code, use_safetensors=True,
                output_loading_info=True)
        except (OSError, ValueError) as exc:
            why = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else type(exc).__name__
            raise ConfigError(f"reward_funcs: could not load reward model '{entry}' ({why}); {accepted()}") from None
        model.config._name_or_path = entry  # its name, as given (not the hub cache's snapshot directory)
        if info["missing_keys"]:  # a fresh, random head would score noise
            missing = ", ".join(sorted(info["missing_keys"])[:3])
            raise ConfigError(f"reward_funcs: '{entry}' is not a trained reward model ({missing} not in its weights: a causal LM?); "
                              "give a model that AutoModelForSequenceClassification (num_labels=1) saved")
    else:
        model, local = entry, None
    source = getattr(model.config, "_name_or_path", "") or ""
    name = source.rstrip("/").split("/")[-1] or type(model).__name__  # TRL's name: the last part of the model's id or path
    labels = model.config.num_labels
    if labels != 1:
        raise ConfigError(f"reward_funcs: reward model '{name}' ({type(model).__name__}) has num_labels {labels}; a reward model is a "
                          "sequence-classification model with num_labels=1, whose one logit is the reward")
    if tokenizer is None:
        tokenizer = _saved_tokenizer(local or (_reachable(source) if source else None), source, name, options)
    if not isinstance(tokenizer, PreTrainedTokenizerBase):
        raise ConfigError(f"reward_processing_classes: {where} is a {type(tokenizer).__name__}, not a transformers tokenizer")
    if tokenizer.pad_token_id is None:
        if tokenizer.eos_token_id is None:
            raise ConfigError(f"reward_processing_classes: the tokenizer of reward model '{name}' has neither a pad nor an EOS token "
                              "to pad with; set tokenizer.pad_token")
        tokenizer.pad_token = tokenizer.eos_token
    text_config = model.config.get_text_config()
    text_config.pad_token_id = tokenizer.pad_token_id  # the model scores the last token that is not padding
    text_config.use_cache = False  # one forward per batch: a KV cache would only take memory
    model.eval().requires_grad_(False).to(options.device)
    return RewardModel(model, tokenizer, name, options)


def _reachable(source: str) -> str | None:
    """Where ``from_pretrained`` can load ``source`` from: itself (a local directory, or a hub id with the hub in reach), its
    snapshot in the local hub cache, or None. With no hub in reach, transformers would still retry the network for seconds."""
    if Path(source).is_dir() or hub_reachable():
        return source
    try:
        cached = try_to_load_from_cache(source, "config.json")
    except ValueError:  # not a valid hub id
        return None
    return str(Path(cached).parent) if isinstance(cached, str) else None


def _saved_tokenizer(local: str | None, source: str, name: str, options: RewardModelOptions) -> PreTrainedTokenizerBase:
    """The tokenizer saved beside the model (TRL's default: from ``source``, found at ``local``), refused in one line where
    there is none."""
    fix = "save its tokenizer beside it (tokenizer.save_pretrained) or pass one in reward_processing_classes"
    if not source:
        raise ConfigError(f"reward_processing_classes: reward model '{name}' has no name_or_path to load a tokenizer from; {fix}")
    if local is None:
        raise ConfigError(f"reward_processing_classes: reward model '{name}' has no tokenizer (none at '{source}', no hub in reach "
                          f"and none in the local hub cache); {fix}")
    try:
        return AutoTokenizer.from_pretrained(local, trust_remote_code=options.trust_remote_code)
    except (OSError, ValueError, TypeError, KeyError):
        raise ConfigError(f"reward_processing_classes: reward model '{name}' has no tokenizer (none could be loaded from '{source}'); "
                          f"{fix}") from None
