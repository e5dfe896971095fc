"""Scoring sampled tokens: per-token log-probs (and entropies) of completions under a model, the second model call of an
LM GRPO step.

The forward pass runs over prompt + completion, with the logits divided by the sampling temperature, so that the ratio
in the loss compares the distributions that were actually sampled from. A group's G rows share one prompt, so by
default the prompt runs once per group and its keys and values are repeated for the G completions (the same log-probs
and gradients as the plain pass). Past :data:`LOGITS_BUDGET_BYTES` of logits the output head is applied in chunks
(:func:`chunked_scores`), so no [B, T, V] tensor is kept for the backward pass. Position ids are counted over the
unpadded tokens, as in sampling (:mod:`grpo_lm.lm.generation`).
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch.utils.checkpoint import checkpoint
from transformers import PreTrainedModel

from grpo_lm.errors import ConfigError
from grpo_lm.lm import fast_decoder
from grpo_lm.lm.generation import cache_argument, position_ids_from_mask, prefill_groups, prompts_in_groups


def token_logprobs(
    model: PreTrainedModel,
    prompt_ids: torch.Tensor,
    prompt_mask: torch.Tensor,
    completion_ids: torch.Tensor,
    completion_mask: torch.Tensor,
    *,
    temperature: float = 1.0,
    with_entropy: bool = False,
    chunk_size: int | None = None,
    group_size: int = 1,
    fast: bool = False,
    entropy_grad: bool = False,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Log-probs [B, T] of the completion tokens (and their entropies [B, T] if asked, detached unless ``entropy_grad``,
    which the entropy bonus needs).

    The forward pass sees prompt + completion but its last token, [B, P + T - 1] (the last token's
    logits would predict nothing, and no later token attends to it); the T logits that predict
    completion tokens are kept, so the [B, T, V] float tensor is the largest one made. With
    ``chunk_size`` > 0 even that is avoided: see :func:`chunked_scores`. ``chunk_size`` None
    (the default) chunks by itself once those logits would pass :data:`LOGITS_BUDGET_BYTES`
    (:func:`auto_chunk_size`); 0 never chunks. With
    ``group_size`` G > 1, rows that come in runs of G equal prompts share one prompt forward:
    see :func:`shared_prompt_logits`. Not under gradient checkpointing, which switches the KV
    cache off in training, so the completion pass would lose its prompt. With ``fast`` the logits
    come from :func:`fast_decoder.shared_prompt_logits` (prompts shared the same way).
    """
    input_ids = torch.cat([prompt_ids, completion_ids[:, :-1]], dim=1)  # [B, P+T-1]
    attention_mask = torch.cat([prompt_mask, completion_mask[:, :-1]], dim=1)
    b, t = completion_ids.shape
    if chunk_size is None:
        chunk_size = auto_chunk_size(b, t, model.config.vocab_size)
    if chunk_size > 0 and not fast:
        return chunked_token_logprobs(model, input_ids, attention_mask, completion_ids, temperature=temperature,
                                      with_entropy=with_entropy, chunk_size=chunk_size, entropy_grad=entropy_grad)
    # fast_decoder takes no checkpointing; the check walks every module, so it is left out there.
    shareable = group_size > 1 and (fast or not _checkpointing(model)) and prompts_in_groups(prompt_ids, prompt_mask, group_size)
    if fast:
        # Chunked, the head is applied by chunked_scores: the pass stops at the final norm's hidden states [B, T, D].
        logits = fast_decoder.shared_prompt_logits(model, prompt_ids, prompt_mask, completion_ids, completion_mask,
                                                 group_size if shareable else 1, position_ids_from_mask(attention_mask),
                                                 project=chunk_size == 0)
        if chunk_size > 0:
            return chunked_scores(logits, model.get_output_embeddings(), completion_ids, temperature=temperature,
                                  with_entropy=with_entropy, chunk_size=chunk_size, entropy_grad=entropy_grad)
    elif shareable:
        logits = shared_prompt_logits(model, prompt_ids, prompt_mask, completion_ids, completion_mask, group_size)
    else:
        logits = model(
            input_ids=input_ids,
            attention_mask=attention_mask,
            position_ids=position_ids_from_mask(attention_mask),
            use_cache=False,
        ).logits[:, -t:, :]  # [B, T, V]: position i predicts token i+1
    logits = logits.float() / temperature
    logp_all = torch.log_softmax(logits, dim=-1)
    logp = logp_all.gather(-1, completion_ids.unsqueeze(-1)).squeeze(-1)  # [B, T]
    entropy = None
    if with_entropy:
        entropy = -(logp_all.exp() * logp_all).sum(dim=-1)  # [B, T]
        entropy = entropy if entropy_grad else entropy.detach()
    return logp, entropy


LOGITS_BUDGET_BYTES = 64 * 2**20
"""Scoring chunks by itself (``logprob_chunk_size`` null) once one call's [B, T, V] float32 logits would pass 64 MiB."""


def auto_chunk_size(batch: int, length: int, vocab: int) -> int:
    """Completion positions per chunk when chunking is automatic: 0 (unchunked) while the [batch, length, vocab] float32 logits fit
    :data:`LOGITS_BUDGET_BYTES`, else the most positions whose [batch, chunk, vocab] logits fit it (at least 1).

    >>> auto_chunk_size(128, 8, 98)  # the built-in model's batch: 0.4 MB of logits
    0
    >>> auto_chunk_size(16, 32, 49_152), auto_chunk_size(16, 32, 151_936)  # SmolLM2's and Qwen's vocabularies: 101 and 311 MB
    (21, 6)
    """
    per_position = batch * vocab * 4
    if per_position * length <= LOGITS_BUDGET_BYTES:
        return 0
    return max(1, LOGITS_BUDGET_BYTES // per_position)


def shared_prompt_logits(
    model: PreTrainedModel,
    prompt_ids: torch.Tensor,
    prompt_mask: torch.Tensor,
    completion_ids: torch.Tensor,
    completion_mask: torch.Tensor,
    group_size: int,
) -> torch.Tensor:
    """The [B, T, V] logits that predict the completion tokens, running each group's prompt once.

    The N = B / G distinct prompts [N, P] go through the model with its KV cache on; the cache
    (keys and values, still in the autograd graph) is repeated G times along the batch, and the
    completions but their last token, [B, T - 1], run on top of it. Logit 0 of each completion is the
    prompt's last logit, repeated; logits 1..T-1 are the completion pass's. Gradients reach the shared
    prompt activations from all G completions, so the update is the plain path's.
    """
    g = group_size
    first = slice(None, None, g)
    head, cache = prefill_groups(model, prompt_ids[first], prompt_mask[first], g)  # prompts [N, P], cache for [B, P]
    first_logits = head.logits[:, -1:, :].repeat_interleave(g, dim=0)  # [B, 1, V]
    if completion_ids.shape[1] == 1:
        return first_logits
    attention_mask = torch.cat([prompt_mask, completion_mask[:, :-1]], dim=1)  # [B, P+T-1]
    p = prompt_ids.shape[1]
    tail = model(input_ids=completion_ids[:, :-1], attention_mask=attention_mask, position_ids=position_ids_from_mask(attention_mask)[:, p:],
                 use_cache=True, **{cache_argument(model): cache})
    return torch.cat([first_logits, tail.logits], dim=1)


def _checkpointing(model: PreTrainedModel) -> bool:
    """Whether the model recomputes activations in the backward pass (transformers 5 renamed the flag; v6 drops the old name)."""
    flag = getattr(model, "is_activation_checkpointing", None)
    return bool(model.is_gradient_checkpointing if flag is None else flag)


def _logits_postprocessed(model: PreTrainedModel) -> bool:
    """Whether the model changes its logits after the output head (Gemma 2's softcapping, Cohere's scale),
    which the chunked path, applying the head itself, would miss."""
    config = model.config
    return bool(getattr(config, "final_logit_softcapping", None)) or getattr(config, "logit_scale", 1.0) not in (None, 1.0)


def chunked_token_logprobs(
    model: PreTrainedModel,
    input_ids: torch.Tensor,
    attention_mask: torch.Tensor,
    completion_ids: torch.Tensor,
    *,
    temperature: float,
    with_entropy: bool,
    chunk_size: int,
    entropy_grad: bool = False,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """What :func:`token_logprobs` returns for a model's own forward, its output head applied in chunks (:func:`chunked_scores`).

    The decoder runs once over ``input_ids``, prompt + completion but its last token, and gives hidden
    states [B, P+T-1, H]; the T that predict completion tokens go to :func:`chunked_scores` with the model's output head.
    """
    if _logits_postprocessed(model):
        raise ConfigError(f"logprob_chunk_size: {type(model).__name__} post-processes its logits after the output head, "
                          "which chunked scoring would skip; set logprob_chunk_size: 0")
    t = completion_ids.shape[1]
    hidden = model.get_decoder()(
        input_ids=input_ids, attention_mask=attention_mask, position_ids=position_ids_from_mask(attention_mask), use_cache=False,
    ).last_hidden_state[:, -t:, :]  # [B, T, H]: position i predicts token i+1
    return chunked_scores(hidden, model.get_output_embeddings(), completion_ids, temperature=temperature, with_entropy=with_entropy,
                          chunk_size=chunk_size, entropy_grad=entropy_grad)


def chunked_scores(
    hidden: torch.Tensor,
    head: torch.nn.Module,
    completion_ids: torch.Tensor,
    *,
    temperature: float,
    with_entropy: bool,
    chunk_size: int,
    entropy_grad: bool = False,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Log-probs [B, T] (and entropies, with their gradient if ``entropy_grad``) of ``completion_ids`` from the hidden
    states [B, T, H] that predict them, ``chunk_size`` positions at a time.

    The output head and the log-softmax run on [B, chunk, H] slices, and each token's log-prob is
    selected from its slice before the slice is freed (a selective log-softmax): the largest
    vocabulary-sized tensor alive is one chunk's, in the forward and in the backward. A bias-free
    linear head (every ``fast_decoder`` model's) goes through :class:`ChunkedHeadLogprobs`, whose
    backward accumulates the head's gradient in one [V, H] buffer. Any other head, or a pass under
    autocast, checkpoints each slice instead, which recomputes its logits in the backward but also
    allocates a [V, H] gradient per slice.
    """
    b, t = completion_ids.shape
    if isinstance(head, torch.nn.Linear) and head.bias is None and not torch.is_autocast_enabled(hidden.device.type):
        logp, entropy = ChunkedHeadLogprobs.apply(hidden.reshape(b * t, -1), head.weight, completion_ids.reshape(-1), temperature,
                                                  chunk_size * b, with_entropy, entropy_grad)
        return logp.view(b, t), entropy.view(b, t) if with_entropy else None

    def score(h: torch.Tensor, ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        logp_all = torch.log_softmax(head(h).float() / temperature, dim=-1)  # [B, chunk, V]
        logp = logp_all.gather(-1, ids.unsqueeze(-1)).squeeze(-1)
        entropy = -(logp_all.exp() * logp_all).sum(dim=-1) if with_entropy else logp.new_empty(0)
        return logp, entropy if entropy_grad else entropy.detach()

    parts = []
    for s in range(0, t, chunk_size):
        h, ids = hidden[:, s:s + chunk_size], completion_ids[:, s:s + chunk_size]
        parts.append(checkpoint(score, h, ids, use_reentrant=False) if torch.is_grad_enabled() else score(h, ids))
    logp = torch.cat([p[0] for p in parts], dim=1)
    return logp, torch.cat([p[1] for p in parts], dim=1) if with_entropy else None


class ChunkedHeadLogprobs(torch.autograd.Function):
    """log_softmax(h W^T / temperature)[token] for N tokens, ``chunk`` at a time, keeping only h, W and the tokens for the backward.

    With z = h W^T / temperature and p = softmax(z), d logp / dz = onehot(token) - p, so for the
    upstream gradient g [N], dz = g (onehot - p) / temperature per chunk; dh = dz W, and dW
    accumulates dz^T h in place into one [V, H] buffer. The logits are float32, as in the plain path.
    Entropies come from the same chunks; with ``entropy_grad`` their upstream gradient gH [N] adds
    dH/dz = -p (log p + H) gH / temperature to dz (H = -sum p log p), else they are non-differentiable.
    """

    @staticmethod
    def forward(ctx: Any, hidden: torch.Tensor, weight: torch.Tensor, ids: torch.Tensor, temperature: float, chunk: int,
                with_entropy: bool, entropy_grad: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        logp = hidden.new_empty(ids.shape[0], dtype=torch.float32)  # [N]
        entropy = hidden.new_empty(ids.shape[0] if with_entropy else 0, dtype=torch.float32)
        for s in range(0, ids.shape[0], chunk):
            logp_all = torch.log_softmax(F.linear(hidden[s:s + chunk], weight).float() / temperature, dim=-1)  # [c, V]
            logp[s:s + chunk] = logp_all.gather(-1, ids[s:s + chunk].unsqueeze(-1)).squeeze(-1)
            if with_entropy:
                entropy[s:s + chunk] = -(logp_all.exp() * logp_all).sum(dim=-1)
            del logp_all  # before the next chunk's logits exist, not after: one [c, V] tensor fewer at a time
        ctx.save_for_backward(hidden, weight, ids)
        ctx.temperature, ctx.chunk, ctx.entropy_grad = temperature, chunk, with_entropy and entropy_grad
        if not ctx.entropy_grad:
            ctx.mark_non_differentiable(entropy)
        return logp, entropy

    @staticmethod
    def backward(ctx: Any, grad_logp: torch.Tensor, grad_entropy: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        hidden, weight, ids = ctx.saved_tensors
        grad_hidden = torch.empty_like(hidden) if ctx.needs_input_grad[0] else None
        grad_weight = torch.zeros_like(weight) if ctx.needs_input_grad[1] else None
        for s in range(0, ids.shape[0], ctx.chunk):
            h = hidden[s:s + ctx.chunk]
            if ctx.entropy_grad:
                logp_all = torch.log_softmax(F.linear(h, weight).float() / ctx.temperature, dim=-1)  # [c, V]
                p = logp_all.exp()
                h_ent = -(p * logp_all).sum(dim=-1, keepdim=True)  # [c, 1]
                g, g_ent = grad_logp[s:s + ctx.chunk].unsqueeze(-1), grad_entropy[s:s + ctx.chunk].unsqueeze(-1)
                dz = -p * (g + g_ent * (logp_all + h_ent))  # [c, V]: -p g from logp, -p (log p + H) gH from H
                dz.scatter_add_(-1, ids[s:s + ctx.chunk].unsqueeze(-1), g)  # + onehot g
                dz = dz.div_(ctx.temperature).to(weight.dtype)
                del logp_all, p
            else:
                dz = _logp_grad_logits(h, weight, ids[s:s + ctx.chunk], grad_logp[s:s + ctx.chunk], ctx.temperature)
            if grad_hidden is not None:
                grad_hidden[s:s + ctx.chunk] = dz @ weight
            if grad_weight is not None:
                grad_weight.addmm_(dz.t(), h)
            del dz  # freed before the next chunk's logits are made: at Qwen's vocabulary, 56 MiB less while the head's backward runs
        return grad_hidden, grad_weight, None, None, None, None, None


def _logp_grad_logits(h: torch.Tensor, weight: torch.Tensor, ids: torch.Tensor, grad_logp: torch.Tensor, temperature: float) -> torch.Tensor:
    """d(sum g logp) / d logits for one chunk, (onehot - p) g / temperature [c, V], worked in place in one buffer."""
    # One [c, V] buffer, worked in place: the logits become -p, then (onehot - p) g / temperature.
    dz = F.linear(h, weight).float().div_(temperature)  # [c, V]
    dz.sub_(dz.amax(dim=-1, keepdim=True)).exp_()
    dz.div_(dz.sum(dim=-1, keepdim=True)).neg_()  # -p
    dz.scatter_add_(-1, ids.unsqueeze(-1), torch.ones_like(dz[:, :1]))  # onehot - p
    return dz.mul_(grad_logp.unsqueeze(-1) / temperature).to(weight.dtype)
