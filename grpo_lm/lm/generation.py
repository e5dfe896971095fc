"""Sampling completions: the first model call of an LM GRPO step (scoring them is :mod:`grpo_lm.lm.logprobs`).

Sampling goes through ``model.generate`` (KV cache on, left-padded prompts), or ``fast_decoder.decode`` with the same
draws. A completion ends at any of the model's EOS ids (:func:`stop_token_ids`, TRL 1.20's list). Everything after its
first EOS is masked out, and the EOS itself is kept, so the policy learns to stop. ``generate`` is given every sampling
value explicitly (:func:`generate_keywords`), so a checkpoint's own ``generation_config`` (Qwen2.5-Instruct ships a
``repetition_penalty`` of 1.05) changes nothing that TRL 1.20 would not let it change.

A group's G rows share one prompt, so by default the prompt is prefilled once per group and its keys and values are
repeated for the G completions (``group_size``; the same samples), as scoring does too. G - 1 of every G prompt forwards
are saved. Position ids are counted over the unpadded tokens, so a left-padded prompt sees the same positions as it
would alone.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from transformers import DynamicCache, PreTrainedModel, PreTrainedTokenizerBase

from grpo_lm.lm import fast_decoder
from grpo_lm.lm.chat import Prompt, adds_special_tokens, has_response_parser, parsed_responses, render_prompts
from grpo_lm.lm.fast_weights import generation_reason


@dataclass
class Rollout:
    """A batch of B = len(prompts) sequences. Token tensors are on the model's device."""

    prompt_ids: torch.Tensor
    """[B, P] left-padded prompt tokens."""
    prompt_mask: torch.Tensor
    """[B, P] 1 on real prompt tokens."""
    completion_ids: torch.Tensor
    """[B, T] sampled tokens, pad after EOS; T is the batch's longest completion (<= max_completion_length), so scoring skips all-pad columns."""
    completion_mask: torch.Tensor
    """[B, T] 1 on tokens up to and including the first EOS."""
    texts: list[str]
    """Decoded completions without special tokens."""
    clipped: torch.Tensor
    """[B] bool, True where the completion reached T tokens without an EOS."""
    attention_mask: torch.Tensor | None = None
    """[B, T] 1 on every real completion-side token, where that is more than ``completion_mask``: an episode's transcript, whose
    environment and tool tokens are attended to but not trained (:mod:`grpo_lm.lm.environments`). None: ``completion_mask``."""
    responses: list[dict[str, Any]] | None = None
    """Conversational prompts and a tokenizer with a ``response_template``: each completion as ``parse_response``'s assistant
    message (:func:`grpo_lm.lm.chat.parsed_responses`), what rewards get, as TRL's; None: ``texts`` are."""

    @property
    def attend_mask(self) -> torch.Tensor:
        """[B, T] the completion-side tokens the model sees when scoring: ``attention_mask``, else ``completion_mask``."""
        return self.completion_mask if self.attention_mask is None else self.attention_mask

    def completion_id_lists(self) -> list[list[int]]:
        """Each completion's token ids without padding (EOS kept), as TRL hands them to rewards."""
        return [ids[:n].tolist() for ids, n in zip(self.completion_ids, self.lengths.tolist())]

    @property
    def lengths(self) -> torch.Tensor:
        """[B] number of completion tokens that count (EOS included)."""
        return self.completion_mask.sum(dim=1)

    def rows(self, sl: slice) -> Rollout:
        """Rows ``sl`` of the batch (an optimizer step's share of a generation round), their padding as it is."""
        return Rollout(self.prompt_ids[sl], self.prompt_mask[sl], self.completion_ids[sl], self.completion_mask[sl], self.texts[sl],
                       self.clipped[sl], None if self.attention_mask is None else self.attention_mask[sl])


def select_rollouts(parts: list[tuple[Rollout, list[int]]], pad_token_id: int) -> Rollout:
    """Rows ``idx`` of each rollout, stacked; prompts are re-left-padded to the widest one.

    Completions are right-padded to the longest one. Used to assemble a batch from several
    generation rounds (dynamic sampling) or shards (gradient accumulation).
    """
    width = max(r.prompt_ids.shape[1] for r, _ in parts)
    length = max(r.completion_ids.shape[1] for r, _ in parts)

    def left_pad(t: torch.Tensor, value: int) -> torch.Tensor:
        return F.pad(t, (width - t.shape[1], 0), value=value)

    def right_pad(t: torch.Tensor, value: int) -> torch.Tensor:
        return F.pad(t, (0, length - t.shape[1]), value=value)

    pick = [(r, torch.tensor(idx, dtype=torch.long, device=r.prompt_ids.device)) for r, idx in parts]
    attention = (torch.cat([right_pad(r.attend_mask[i], 0) for r, i in pick])
                 if any(r.attention_mask is not None for r, _ in parts) else None)
    return Rollout(
        prompt_ids=torch.cat([left_pad(r.prompt_ids[i], pad_token_id) for r, i in pick]),
        prompt_mask=torch.cat([left_pad(r.prompt_mask[i], 0) for r, i in pick]),
        completion_ids=torch.cat([right_pad(r.completion_ids[i], pad_token_id) for r, i in pick]),
        completion_mask=torch.cat([right_pad(r.completion_mask[i], 0) for r, i in pick]),
        texts=[r.texts[j] for r, idx in parts for j in idx],
        clipped=torch.cat([r.clipped[i] for r, i in pick]),
        attention_mask=attention,
        responses=([r.responses[j] for r, idx in parts for j in idx]  # type: ignore[index]
                   if all(r.responses is not None for r, _ in parts) else None),
    )


def stop_token_ids(tokenizer_eos: int | None, declared: int | Sequence[int] | None, end_of_turn: int | None = None) -> list[int]:
    """The token ids that end a completion, as TRL 1.20's ``GRPOTrainer`` lists them (its ``eos_token_ids``).

    ``declared`` is the model's ``generation_config.eos_token_id`` (one id, a list, or None); ``end_of_turn`` the chat
    template's end-of-turn token (:func:`grpo_lm.lm.chat.end_of_turn_token_id`), given for conversational data, where TRL
    appends it to that list when it is not there. The tokenizer's EOS comes first unless the list already has it.
    Each id ends a completion in generation, in its mask (the first of any of them) and in "clipped".

    >>> stop_token_ids(2, None), stop_token_ids(2, 2), stop_token_ids(2, [5, 2])
    ([2], [2], [5, 2])
    >>> stop_token_ids(7, [2, 5], end_of_turn=9)
    [7, 2, 5, 9]
    """
    ids = [] if declared is None else [declared] if isinstance(declared, int) else list(declared)
    if end_of_turn is not None and end_of_turn not in ids:
        ids.append(end_of_turn)
    if tokenizer_eos is not None and tokenizer_eos not in ids:
        ids.insert(0, tokenizer_eos)
    return ids


def eos_token_ids(model: PreTrainedModel, tokenizer: PreTrainedTokenizerBase) -> list[int]:
    """:func:`stop_token_ids` of this model and tokenizer. A conversational run has already added the template's end-of-turn
    token to ``model.generation_config.eos_token_id`` (:func:`grpo_lm.lm.preparation.prepare_model`, as TRL does)."""
    config = getattr(model, "generation_config", None)  # a peft model forwards it to its base model
    return stop_token_ids(tokenizer.eos_token_id, getattr(config, "eos_token_id", None))


def completion_mask(completion_ids: torch.Tensor, eos_token_id: int | Sequence[int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Mask [B, T] that is 1 up to and including the first EOS (of any id in ``eos_token_id``), and a [B] flag for "no EOS".

    >>> m, clipped = completion_mask(torch.tensor([[5, 1, 7], [5, 6, 7], [3, 6, 1]]), eos_token_id=[1, 6])
    >>> m.tolist(), clipped.tolist()
    ([[1, 1, 0], [1, 1, 0], [1, 1, 0]], [False, False, False])
    """
    ids = [eos_token_id] if isinstance(eos_token_id, int) else list(eos_token_id)
    is_eos = torch.isin(completion_ids, torch.tensor(ids, device=completion_ids.device))  # [B, T]
    has_eos = is_eos.any(dim=1)  # [B]
    first_eos = torch.where(has_eos, is_eos.int().argmax(dim=1), completion_ids.shape[1])  # [B]
    positions = torch.arange(completion_ids.shape[1], device=completion_ids.device).unsqueeze(0)  # [1, T]
    mask = (positions <= first_eos.unsqueeze(1)).long()
    return mask, ~has_eos


SAMPLING_ONLY = ("temperature", "top_p", "top_k", "min_p", "typical_p", "epsilon_cutoff", "eta_cutoff", "top_h")
"""generate keywords that only shape sampling (its warpers): greedy decoding leaves them out."""


def generate_keywords(*, greedy: bool, temperature: float = 1.0, top_p: float = 1.0, top_k: int = 0, repetition_penalty: float = 1.0,
                      min_p: float | None = None, generation_kwargs: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The sampling keywords ``generate`` is given beside the lengths and token ids, as TRL 1.20 gives them.

    Every value that TRL sets is explicit, so the checkpoint's ``generation_config`` cannot change it: temperature, top_p,
    top_k (0, not None, which would fall back to 50) and ``repetition_penalty``. ``min_p`` is passed only when set: TRL's
    None leaves a checkpoint's own ``min_p`` in force, as generate fills unset values from it. ``generation_kwargs`` (the
    config's, already checked by :func:`grpo_lm.generation_kwargs.take_generation_kwargs`) come last and win, as in TRL. Greedy
    decoding keeps only the keywords that are not sampling warpers (:data:`SAMPLING_ONLY`).

    >>> generate_keywords(greedy=True, repetition_penalty=1.1, generation_kwargs={"top_h": 0.5, "no_repeat_ngram_size": 2})
    {'repetition_penalty': 1.1, 'no_repeat_ngram_size': 2}
    """
    out: dict[str, Any] = {"temperature": temperature, "top_p": top_p, "top_k": top_k, "repetition_penalty": repetition_penalty}
    if min_p is not None:
        out["min_p"] = min_p
    out.update(generation_kwargs or {})
    return {k: v for k, v in out.items() if k not in SAMPLING_ONLY} if greedy else out


def position_ids_from_mask(attention_mask: torch.Tensor) -> torch.Tensor:
    """Positions 0, 1, ... over the attended tokens; padding gets 0. Shape as the mask, [B, L]."""
    return (attention_mask.long().cumsum(dim=1) - 1).clamp(min=0)


@torch.no_grad()
def sample(
    model: PreTrainedModel,
    tokenizer: PreTrainedTokenizerBase,
    prompts: list[Prompt],
    *,
    max_completion_length: int,
    chat_template_kwargs: dict[str, Any] | None = None,
    greedy: bool = False,
    temperature: float = 1.0,
    top_p: float = 1.0,
    top_k: int = 0,
    group_size: int = 1,
    fast: bool = False,
    min_new_tokens: int = 1,
    repetition_penalty: float = 1.0,
    min_p: float | None = None,
    generation_kwargs: Mapping[str, Any] | None = None,
) -> Rollout:
    """Sample (or greedily decode) one completion per prompt; repeat prompts for a group.

    EOS is forbidden before ``min_new_tokens`` tokens (0: a completion may be EOS alone, as TRL samples; the loss then
    still learns from that one token). A conversational prompt (a list of messages) is rendered with the tokenizer's chat template
    (:func:`grpo_lm.lm.chat.render_prompts`, with ``chat_template_kwargs``) and tokenized without special tokens; text is
    tokenized with them, as TRL does (a BOS where the tokenizer adds one). For conversations and a tokenizer with a
    ``response_template`` the rollout's ``responses`` are its ``parse_response`` messages.
    With ``group_size`` G > 1 and the prompts in runs of G equal ones, each distinct prompt is
    prefilled once (see :func:`shared_prompt_cache`); the samples are drawn as without it. With
    ``fast`` (the caller checks ``fast_weights.unsupported_reason`` and ``fast_weights.generation_reason``) the tokens
    come from :func:`fast_decoder.decode` instead of ``model.generate``: the same draws, fewer operators.
    ``repetition_penalty``, ``min_p`` and ``generation_kwargs`` are TRL's (:func:`generate_keywords`).
    """
    device = next(model.parameters()).device
    tokenizer.padding_side = "left"
    special = adds_special_tokens(prompts)
    texts = render_prompts(tokenizer, prompts, chat_template_kwargs)
    grouped = (group_size > 1 and len(texts) % group_size == 0
               and all(p == texts[i - i % group_size] for i, p in enumerate(texts)))
    if grouped:
        # Runs of G equal prompts: tokenize each once (1.0 against 2.2 ms for a 16 x 8 round of addition prompts).
        distinct = tokenizer(texts[::group_size], return_tensors="pt", padding=True, add_special_tokens=special)
        enc = {key: distinct[key].repeat_interleave(group_size, dim=0).to(device) for key in ("input_ids", "attention_mask")}
    else:
        enc = tokenizer(texts, return_tensors="pt", padding=True, add_special_tokens=special).to(device)
    rollout = sample_encoded(model, tokenizer, enc, max_completion_length=max_completion_length, greedy=greedy, temperature=temperature,
                             top_p=top_p, top_k=top_k, group_size=group_size if grouped else 1, fast=fast, min_new_tokens=min_new_tokens,
                             repetition_penalty=repetition_penalty, min_p=min_p, generation_kwargs=generation_kwargs)
    if not special and has_response_parser(tokenizer):
        prompt_ids = [ids[m.bool()].tolist() for ids, m in zip(rollout.prompt_ids, rollout.prompt_mask)]
        rollout.responses = parsed_responses(tokenizer, prompt_ids, rollout.completion_id_lists())
    return rollout


@torch.no_grad()
def sample_encoded(
    model: PreTrainedModel,
    tokenizer: PreTrainedTokenizerBase,
    enc: Any,
    *,
    max_completion_length: int,
    greedy: bool = False,
    temperature: float = 1.0,
    top_p: float = 1.0,
    top_k: int = 0,
    group_size: int = 1,
    fast: bool = False,
    min_new_tokens: int = 1,
    repetition_penalty: float = 1.0,
    min_p: float | None = None,
    generation_kwargs: Mapping[str, Any] | None = None,
) -> Rollout:
    """:func:`sample` from left-padded token ids (``enc``: ``input_ids`` and ``attention_mask`` [B, P] on the model's device),
    ``group_size`` G > 1 only where the rows come in runs of G equal ones. An episode's later turns start here, from the
    transcript's own ids, so that no turn is re-tokenized differently from how it was sampled."""
    grouped = group_size > 1
    eos = eos_token_ids(model, tokenizer)
    keywords = generate_keywords(greedy=greedy, temperature=temperature, top_p=top_p, top_k=top_k, repetition_penalty=repetition_penalty,
                                 min_p=min_p, generation_kwargs=generation_kwargs)
    if fast:  # no dropout in fast_decoder, so no switch to eval mode (transformers' train() and eval() cost 2 ms each here)
        checkpoint = getattr(model, "generation_config", None)
        reason = generation_reason(checkpoint, keywords)
        if reason is not None:
            raise ValueError(f"fast sampling cannot apply {reason}; sample with fast=False")
        out = fast_decoder.decode(model, enc["input_ids"], enc["attention_mask"], position_ids_from_mask(enc["attention_mask"]),
                                  max_new_tokens=max_completion_length, eos_token_id=eos, pad_token_id=tokenizer.pad_token_id,
                                  greedy=greedy, temperature=keywords.get("temperature", 1.0), top_p=keywords.get("top_p", 1.0),
                                  top_k=keywords.get("top_k", 0), group_size=group_size, min_new_tokens=min_new_tokens,
                                  repetition_penalty=keywords["repetition_penalty"],
                                  min_p=keywords.get("min_p", getattr(checkpoint, "min_p", None)))  # unset: the checkpoint's, as generate
        return _rollout(tokenizer, enc, out, eos)
    was_training = model.training
    model.eval()
    cache: dict[str, DynamicCache] = {}
    # Every prompt needs a real token before the last column, or its prefill row would be all padding.
    if grouped and enc["input_ids"].shape[1] > 1 and bool(enc["attention_mask"][:, -2].all()):
        cache = shared_prompt_cache(model, enc["input_ids"], enc["attention_mask"], group_size)
    out = model.generate(
        input_ids=enc["input_ids"],
        attention_mask=enc["attention_mask"],
        max_new_tokens=max_completion_length,
        min_new_tokens=min_new_tokens,
        do_sample=not greedy,
        pad_token_id=tokenizer.pad_token_id,
        eos_token_id=eos,
        use_cache=True,
        **cache,
        **keywords,
    )
    model.train(was_training)
    return _rollout(tokenizer, enc, out[:, enc["input_ids"].shape[1]:], eos)


def _rollout(tokenizer: PreTrainedTokenizerBase, enc: Any, completion_ids: torch.Tensor, eos: list[int]) -> Rollout:
    """The Rollout of the encoded prompts and the new tokens [B, <= max_completion_length], which end at any id of ``eos``.

    Generation stops once every row has its EOS, so a batch narrower than max_completion_length
    means every completion ended (none is clipped).
    """
    mask, clipped = completion_mask(completion_ids, eos)
    completion_ids = completion_ids.masked_fill(mask == 0, tokenizer.pad_token_id)
    texts = tokenizer.batch_decode(completion_ids, skip_special_tokens=True)
    return Rollout(enc["input_ids"], enc["attention_mask"], completion_ids, mask, texts, clipped)


def prompts_in_groups(prompt_ids: torch.Tensor, prompt_mask: torch.Tensor, group_size: int) -> bool:
    """Whether the [B, P] prompts come in runs of ``group_size`` equal rows (as a rollout's groups do)."""
    b = prompt_ids.shape[0]
    if b % group_size:
        return False
    first = slice(None, None, group_size)
    return bool((prompt_ids.view(b // group_size, group_size, -1) == prompt_ids[first].unsqueeze(1)).all()
                and (prompt_mask.view(b // group_size, group_size, -1) == prompt_mask[first].unsqueeze(1)).all())


def shared_prompt_cache(model: PreTrainedModel, prompt_ids: torch.Tensor, prompt_mask: torch.Tensor, group_size: int) -> dict[str, DynamicCache]:
    """A KV cache of the [B, P] prompts' first P - 1 columns, computed once per group and repeated G times.

    ``generate`` given this cache runs only the last prompt column (real for every row, as the
    prompts are left-padded) and the new tokens. The prefill of B rows, the one forward of a
    rollout whose cost grows with the prompt (P positions against one per decode step), shrinks to
    B / G rows. The caller makes sure that every prompt has at least two tokens.
    """
    first = slice(None, None, group_size)
    _, cache = prefill_groups(model, prompt_ids[first, :-1], prompt_mask[first, :-1], group_size)  # [N, P-1] prefilled
    return {cache_argument(model): cache}


def prefill_groups(model: PreTrainedModel, ids: torch.Tensor, mask: torch.Tensor, group_size: int) -> tuple[Any, DynamicCache]:
    """Run the N distinct prompts [N, L] once with the KV cache on; returns the model output and the cache repeated G times.

    The repeat keeps each prompt's G copies adjacent, [N, heads, L, d] -> [N*G, heads, L, d], the
    layout of a rollout's groups. Under autograd the repeated keys and values stay in the graph.
    """
    cache = DynamicCache(config=model.config)
    out = model(input_ids=ids, attention_mask=mask, position_ids=position_ids_from_mask(mask), use_cache=True,
                **{cache_argument(model): cache})  # fills the cache in place
    cache.batch_repeat_interleave(group_size)
    return out, cache


def cache_argument(model: PreTrainedModel) -> str:
    """The forward's name for the KV cache: ``cache`` in recent transformers 5 releases, ``past_key_values`` in earlier ones."""
    base = model.get_base_model() if hasattr(model, "get_base_model") else model  # a peft model forwards **kwargs
    return "cache" if "cache" in inspect.signature(base.forward).parameters else "past_key_values"


