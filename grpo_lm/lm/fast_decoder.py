"""A lean forward pass and decode loop for the Llama family of decoders, run on the model's own parameters.

It covers ``LlamaForCausalLM`` (SmolLM is one), ``MistralForCausalLM`` without a sliding window,
``Qwen2ForCausalLM`` (biases on q, k and v) and ``Qwen3ForCausalLM`` (an RMSNorm over each head's
q and k, and an explicit ``head_dim``). These share one block: RMSNorm, rotary position
embeddings, grouped-query attention, a SwiGLU MLP, and a tied or untied head.

For a small model on a CPU, ``transformers``' modules spend most of their time between the
matmuls: a decode step of the built-in tiny model (width 128, 4 layers) is 2 MFLOP per token, spread
over dozens of operators per layer. This module computes the same function as ``modeling_llama``,
``modeling_mistral``, ``modeling_qwen2`` and ``modeling_qwen3`` with fewer operators:

* **q, k and v take one matmul**, from weights concatenated on each call. In training the
  concatenation is inside autograd, so the gradients land on the model's own ``q_proj``,
  ``k_proj`` and ``v_proj``. The same goes for ``gate_proj`` and ``up_proj``, whose concatenation is
  the largest weight of a block ([2 I, D]): under autograd :class:`ConcatLinear` forms it for the
  matmul and again in the backward pass, rather than keeping a copy of it alive between the two.
* **SwiGLU keeps only [gate | up] for the backward pass** (:class:`SwiGLUDown`): ``silu(gate)`` and
  the product are recomputed there, rather than saved, two [n, I] tensors a layer less.
* **The embedding's gradient is added into the weight's own ``.grad``** (:class:`EmbeddingIntoGrad`).
  With a tied head, autograd would hold the head's [V, D] gradient while the lookup's backward
  builds a second dense [V, D] one, then add them: at Qwen's 151,936-entry vocabulary that is
  545 MB of float32 more at the peak of the backward pass.
* **The rotary embedding is one complex multiply.** The q and k rows of each head are permuted from
  transformers' half-split layout (dims i and i + d/2 rotate together) into adjacent pairs. One
  permutation is applied to both q and k, so every q.k dot product, and hence the attention, is
  unchanged. v and the output projection are left alone.
* **The 1/sqrt(d) scale sits in the q weights** (and bias), or, where q is normalised per head
  (Qwen3), in the q norm's weight, which comes after the projection. Attention is written out: two
  matmuls and a float32 softmax. At a few dozen keys, torch's fused CPU kernel took 300-580 us a call.
  Over fewer than 16 keys the softmax is written out too (:func:`key_softmax`): there torch's CPU
  kernel took 477 us on [128, 4, 8, 14], forward and backward 701 us, against 83 and 171 here.
  Biases (Qwen2's q/k/v, or ``attention_bias`` / ``mlp_bias`` elsewhere) are concatenated and paired
  like their weights.
* **Several segments share one pass** (:class:`Segment`): a group's prompt, run once, and its G
  completions, which attend to the prompt's keys and values repeated G times. The per-token
  operators run once on all their tokens.
* **Padding skips the per-token operators** (``Segment.real``), and so do the rows that have
  finished decoding.
* **Decoding writes into a preallocated KV cache** (:class:`StaticKV`) instead of concatenating,
  builds its mask once, and samples the way ``generate`` does (:func:`decode`), repetition penalty and min-p included.

Departures from transformers: none in the maths, which matches to float rounding (tests compare
log-probs, gradients and sampled tokens for each architecture). There is no dropout, so a model
with ``attention_dropout`` > 0 is refused, and no sliding window, so a model that uses one is
refused. :func:`unsupported_reason` lists what is covered: one of the four classes, with
``nn.Linear`` projections, silu, and a rotary table that does not depend on the sequence length.
A peft LoRA adapter on the projections runs here too (:func:`projection`). Without gradients
(sampling, the reference) each adapted weight is merged once per call, W + (alpha / r) B A: one
matmul a projection, as for a plain model. Under autograd, q/k/v, o and gate/up keep W frozen and
add the low-rank path (x A^T) B^T (:class:`LowRank`, the adapters of a fused projection side by
side), so the backward pass forms no dense [out, in] weight gradient; ``down_proj``, whose input
lives only inside :class:`SwiGLUDown`, is merged inside autograd instead. Either way it is peft's
function, to float rounding. An adapter with dropout (p > 0), DoRA, a LoRA bias or a quantised base
layer is not covered. Everything else runs through the model's own forward: other architectures,
and (the trainer decides) gradient checkpointing, chunked scoring and the sharded engines.

This module holds the forward pass, the KV cache and the decode loop. The custom autograd operators
(``ConcatLinear``, ``SwiGLUDown``, ``EmbeddingIntoGrad``, ``key_softmax``) are :mod:`grpo_lm.lm.fast_kernels`;
the coverage check (``unsupported_reason``) and the fused weights, LoRA included, :mod:`grpo_lm.lm.fast_weights`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from transformers import PreTrainedModel
from transformers.generation.logits_process import (
    LogitsProcessorList,
    MinPLogitsWarper,
    RepetitionPenaltyLogitsProcessor,
    TemperatureLogitsWarper,
    TopKLogitsWarper,
    TopPLogitsWarper,
)

from grpo_lm.lm.fast_kernels import ConcatLinear, embed, key_softmax, swiglu_down
from grpo_lm.lm.fast_weights import Weights, weights


class StaticKV:
    """A preallocated cache [B, KV, max_len, hd] per layer, written in place (no autograd): a decode step costs no concatenation."""

    def __init__(self, w: Weights, batch: int, max_len: int, like: torch.Tensor):
        shape = (batch, w.kv_heads, max_len, w.head_dim)
        self.layers = [(like.new_empty(shape), like.new_empty(shape)) for _ in w.layers]
        self.length = 0

    def extend(self, i: int, k: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        ck, cv = self.layers[i]
        end = self.length + k.shape[2]
        ck[:, :, self.length:end] = k
        cv[:, :, self.length:end] = v
        if i == len(self.layers) - 1:
            self.length = end
        return ck[:, :, :end], cv[:, :, :end]


def attention_bias(key_mask: torch.Tensor, num_queries: int, dtype: torch.dtype) -> torch.Tensor:
    """Additive mask [B, 1, S, K] for S queries that are the last S of K keys: 0 where attended, -inf elsewhere.

    A query attends to real keys at or before its own position, and always to itself, so a padding
    query's row is never all -inf (its output is garbage that nothing reads, but not NaN, which
    would reach the gradients).
    """
    k = key_mask.shape[1]
    q_pos = torch.arange(k - num_queries, k, device=key_mask.device).unsqueeze(1)  # [S, 1]
    k_pos = torch.arange(k, device=key_mask.device).unsqueeze(0)  # [1, K]
    allowed = ((k_pos <= q_pos) & key_mask.bool().unsqueeze(1)) | (k_pos == q_pos)  # [B, S, K]
    return torch.zeros(allowed.shape, dtype=dtype, device=key_mask.device).masked_fill_(~allowed, float("-inf")).unsqueeze(1)


@dataclass
class Segment:
    """Rows [b, s] of tokens that go through one :func:`forward` pass together with other segments.

    The segments share every per-token operator (norms, projections, MLP), which then run once on
    all their tokens; each attends only within itself and to its ``kv``.
    """

    ids: torch.Tensor
    """[b, s] token ids."""
    positions: torch.Tensor
    """[b, s] position ids."""
    bias: torch.Tensor
    """[b, 1, s, K] additive mask over the K keys: ``kv``'s, then these s (see :func:`attention_bias`)."""
    kv: StaticKV | int | None = None
    """Earlier keys and values: a cache, or G (an int) for the previous segment's own ones, repeated G times along the batch."""
    keep: slice | None = None
    """The positions whose logits are returned (all by default)."""
    real: torch.Tensor | None = None
    """[b, s] bool, where given: only these tokens go through the per-token operators. The others
    (padding, finished rows) enter attention as zero vectors, which their masks hide, and come out as zeros."""

    def rows(self) -> torch.Tensor | None:
        """Indices [n] of the real tokens in the flattened [b * s] segment (None: all of them)."""
        return None if self.real is None else self.real.reshape(-1).nonzero().squeeze(1)


def forward(w: Weights, segments: list[Segment], project: bool = True) -> tuple[list[torch.Tensor], list[list[tuple[torch.Tensor, torch.Tensor]]]]:
    """Logits [b, s', V] per segment (with ``project`` False, the final-normed hidden states [b, s', D] that the head
    would take), and per segment each layer's own keys and values, [b, KV, s, hd].

    The residual stream is one [n, D] matrix over the segments' n real tokens, so a projection is
    a single matmul however many segments there are (a group's prompt and its completions, say).
    Only attention sees each segment's [b, s] layout.
    """
    h, kvh, hd = w.heads, w.kv_heads, w.head_dim
    g = h // kvh
    picks = [seg.rows() for seg in segments]
    sizes = [seg.ids.numel() if pick is None else pick.numel() for seg, pick in zip(segments, picks)]
    positions = _flat([_pick(seg.positions.reshape(-1), pick) for seg, pick in zip(segments, picks)])  # [n]
    angles = positions.unsqueeze(-1).float() * w.inv_freq  # [n, hd/2]
    rot = torch.polar(torch.full_like(angles, w.rope_scale), angles).unsqueeze(1)  # [n, 1, hd/2] complex
    biases = []
    for seg in segments:  # queries of one kv head side by side, [b, 1, g*s, K]
        b, s = seg.ids.shape
        biases.append(seg.bias if g == 1 else seg.bias.unsqueeze(2).expand(b, 1, g, s, seg.bias.shape[-1]).reshape(b, 1, g * s, -1))
    ids = _flat([_pick(seg.ids.reshape(-1), pick) for seg, pick in zip(segments, picks)])  # [n]
    x = embed(ids, w.embed)  # [n, D]
    new_kv: list[list[tuple[torch.Tensor, torch.Tensor]]] = [[] for _ in segments]
    for i, layer in enumerate(w.layers):
        normed = F.rms_norm(x, (x.shape[-1],), layer.norm1, w.eps)
        qkv = F.linear(normed, layer.qkv, layer.qkv_bias)
        if layer.qkv_lora is not None:
            qkv = qkv + layer.qkv_lora(normed)
        qkv = qkv.view(-1, h + 2 * kvh, hd)  # [n, H+2KV, hd]
        qk = qkv[:, :h + kvh]
        if layer.q_norm is not None:  # Qwen3: RMSNorm over each head's q and k, before the rotary
            qk = torch.cat([F.rms_norm(qk[:, :h], (hd,), layer.q_norm, w.eps), F.rms_norm(qk[:, h:], (hd,), layer.k_norm, w.eps)], dim=1)
        qk = torch.view_as_real(torch.view_as_complex(qk.float().unflatten(-1, (hd // 2, 2))) * rot).flatten(-2).to(x.dtype)
        outs = []
        for j, (seg, pick, bias, qk_rows, v_rows) in enumerate(zip(segments, picks, biases, qk.split(sizes), qkv[:, h + kvh:].split(sizes))):
            b, s = seg.ids.shape
            qk_rows, v_rows = _unpick(qk_rows, pick, b * s), _unpick(v_rows, pick, b * s)  # [b*s, ...]
            q = qk_rows[:, :h].view(b, s, h, hd).transpose(1, 2)  # [b, H, s, hd]
            k = qk_rows[:, h:].view(b, s, kvh, hd).transpose(1, 2)  # [b, KV, s, hd]
            v = v_rows.view(b, s, kvh, hd).transpose(1, 2)
            new_kv[j].append((k, v))
            if isinstance(seg.kv, int):
                pk, pv = new_kv[j - 1][i]
                k, v = torch.cat([pk.repeat_interleave(seg.kv, dim=0), k], dim=2), torch.cat([pv.repeat_interleave(seg.kv, dim=0), v], dim=2)
            elif seg.kv is not None:
                k, v = seg.kv.extend(i, k, v)  # [b, KV, K, hd]
            scores = torch.matmul(q.reshape(b, kvh, g * s, hd), k.transpose(-1, -2)) + bias  # [b, KV, g*s, K]
            out = torch.matmul(key_softmax(scores).to(v.dtype), v)  # [b, KV, g*s, hd]
            outs.append(_pick(out.view(b, h, s, hd).transpose(1, 2).reshape(b * s, h * hd), pick))
        attended = _flat(outs)  # [n, H hd]
        x = x + F.linear(attended, layer.o, layer.o_bias)
        if layer.o_lora is not None:
            x = x + layer.o_lora(attended)
        normed = F.rms_norm(x, (x.shape[-1],), layer.norm2, w.eps)
        gate_up = (ConcatLinear.apply(normed, *layer.gate_up, layer.gate_up_bias) if isinstance(layer.gate_up, tuple)
                   else F.linear(normed, layer.gate_up, layer.gate_up_bias))
        if layer.gate_up_lora is not None:
            gate_up = gate_up + layer.gate_up_lora(normed)
        x = x + swiglu_down(gate_up, layer.down, layer.down_bias)
    kept = []
    for seg, pick, rows in zip(segments, picks, x.split(sizes)):
        rows = _unpick(rows, pick, seg.ids.numel()).view(*seg.ids.shape, -1)  # [b, s, D]
        kept.append(rows if seg.keep is None else rows[:, seg.keep])
    out = F.rms_norm(_flat([r.reshape(-1, r.shape[-1]) for r in kept]), (x.shape[-1],), w.norm, w.eps)
    if project:
        out = F.linear(out, w.head)
    return [part.view(*r.shape[:2], -1) for part, r in zip(out.split([r.shape[0] * r.shape[1] for r in kept]), kept)], new_kv


def _pick(flat: torch.Tensor, rows: torch.Tensor | None) -> torch.Tensor:
    """Rows ``rows`` of a flattened segment [b * s, ...] (all of them if None)."""
    return flat if rows is None else flat[rows]


def _unpick(picked: torch.Tensor, rows: torch.Tensor | None, n: int) -> torch.Tensor:
    """The inverse of :func:`_pick`: [len(rows), ...] back to [n, ...], zeros elsewhere."""
    return picked if rows is None else picked.new_zeros(n, *picked.shape[1:]).index_copy(0, rows, picked)


def _padded(mask: torch.Tensor) -> torch.Tensor | None:
    """A segment's ``real`` for this [b, s] mask: None when every token is real (nothing to skip)."""
    return None if bool(mask.all()) else mask.bool()


def _flat(parts: list[torch.Tensor]) -> torch.Tensor:
    """The segments' [n_j, ...] tensors as one [sum n_j, ...] (no copy for a single segment)."""
    return parts[0] if len(parts) == 1 else torch.cat(parts)


def shared_prompt_logits(
    model: PreTrainedModel,
    prompt_ids: torch.Tensor,
    prompt_mask: torch.Tensor,
    completion_ids: torch.Tensor,
    completion_mask: torch.Tensor,
    group_size: int,
    positions: torch.Tensor,
    project: bool = True,
) -> torch.Tensor:
    """The [B, T, V] logits that predict the completion tokens, each group's prompt run once (as ``logprobs.shared_prompt_logits``).
    With ``project`` False, the final-normed hidden states [B, T, D] instead, for a head applied in chunks.

    ``positions`` [B, P + T - 1] are the position ids of the pass's inputs. The N distinct prompts and the B
    completions are two segments of one pass; the completions attend to their prompt's keys and
    values repeated G times. With ``group_size`` 1 it is one plain forward over prompt + completion.
    The last completion token is not an input: its logits would predict nothing and no later
    token attends to it, so the pass takes P + T - 1 positions (at T = 8, 1/8 of the completions' work).
    """
    w = weights(model)
    p, t = prompt_ids.shape[1], completion_ids.shape[1]
    key_mask = torch.cat([prompt_mask, completion_mask[:, :-1]], dim=1)  # [B, P+T-1]: the keys any query sees
    inputs, input_mask = completion_ids[:, :-1], completion_mask[:, :-1]  # [B, T-1]: the completion tokens that predict a next one
    dtype = w.embed.dtype
    if group_size == 1:
        whole = Segment(torch.cat([prompt_ids, inputs], dim=1), positions, attention_bias(key_mask, p + t - 1, dtype), keep=slice(p - 1, None),
                        real=_padded(key_mask))
        return forward(w, [whole], project)[0][0]
    first = slice(None, None, group_size)
    segments = [Segment(prompt_ids[first], positions[first, :p], attention_bias(prompt_mask[first], p, dtype), keep=slice(-1, None),
                        real=_padded(prompt_mask[first]))]
    if t > 1:
        segments.append(Segment(inputs, positions[:, p:], attention_bias(key_mask, t - 1, dtype), kv=group_size, real=_padded(input_mask)))
    outs, _ = forward(w, segments, project)
    return torch.cat([outs[0].repeat_interleave(group_size, dim=0), *outs[1:]], dim=1)


@torch.no_grad()
def decode(
    model: PreTrainedModel,
    prompt_ids: torch.Tensor,
    prompt_mask: torch.Tensor,
    positions: torch.Tensor,
    *,
    max_new_tokens: int,
    eos_token_id: int | Sequence[int],
    pad_token_id: int,
    greedy: bool = False,
    temperature: float = 1.0,
    top_p: float = 1.0,
    top_k: int = 0,
    group_size: int = 1,
    min_new_tokens: int = 1,
    repetition_penalty: float = 1.0,
    min_p: float | None = None,
) -> torch.Tensor:
    """New tokens [B, <= max_new_tokens] after the left-padded prompts [B, P], sampled as ``model.generate`` samples them.

    Per step, as in ``generate`` (``_get_logits_processor``'s order): the last logits in float32, the repetition penalty
    (over the prompt's real tokens and those sampled so far; 1.0 is off), every EOS id (``eos_token_id``: one id or the
    model's list) forbidden for the first ``min_new_tokens`` tokens (0: none), then temperature, top-k, top-p and min-p
    (transformers' own processors), then softmax and one ``torch.multinomial`` draw per row (or argmax, where the warpers
    do not apply). A row ends at the first of its EOS ids. Finished rows get ``pad_token_id`` and skip the per-token
    operators, and the loop stops once every row has its EOS. So under one seed the tokens are generate's, up to float
    rounding in the logits. ``positions`` [B, P] are the prompts' position ids. With ``group_size`` G > 1 the prompts must
    come in runs of G equal rows; each distinct prompt is prefilled once and its cache written G times.
    """
    w = weights(model)
    b, p = prompt_ids.shape
    dtype = w.embed.dtype
    eos = torch.tensor([eos_token_id] if isinstance(eos_token_id, int) else list(eos_token_id), device=prompt_ids.device)  # [E]
    cache = StaticKV(w, b, p + max_new_tokens, w.embed)
    if group_size > 1:
        first = slice(None, None, group_size)
        (logits,), (prompt_kv,) = forward(w, [Segment(prompt_ids[first], positions[first], attention_bias(prompt_mask[first], p, dtype),
                                                      keep=slice(-1, None), real=_padded(prompt_mask[first]))])
        for (ck, cv), (k, v) in zip(cache.layers, prompt_kv):
            ck[:, :, :p] = k.repeat_interleave(group_size, dim=0)
            cv[:, :, :p] = v.repeat_interleave(group_size, dim=0)
        cache.length = p
        logits = logits[:, -1].repeat_interleave(group_size, dim=0)  # [B, V]
    else:
        logits = forward(w, [Segment(prompt_ids, positions, attention_bias(prompt_mask, p, dtype), kv=cache, keep=slice(-1, None),
                                     real=_padded(prompt_mask))])[0][0][:, -1]
    penalty = LogitsProcessorList()  # before the EOS mask, as in generate; it reads the sequence so far
    if repetition_penalty != 1.0:  # generate's padding lengths: each row's left padding is not penalised
        penalty.append(RepetitionPenaltyLogitsProcessor(float(repetition_penalty), prompt_ignore_length=(prompt_mask != 0).int().argmax(dim=1)))
    warpers = LogitsProcessorList()
    if not greedy:
        if temperature != 1.0:
            warpers.append(TemperatureLogitsWarper(temperature))
        if top_k:
            warpers.append(TopKLogitsWarper(top_k))
        if top_p < 1.0:
            warpers.append(TopPLogitsWarper(top_p))
        if min_p is not None:
            warpers.append(MinPLogitsWarper(min_p))
    # The sequence as generate's input_ids grow, [B, P + N]; only the repetition penalty reads it.
    sequence = torch.cat([prompt_ids, prompt_ids.new_full((b, max_new_tokens), pad_token_id)], dim=1) if penalty else prompt_ids
    # Every generated position is a real key; the prompts keep their padding masked. [B, 1, 1, P + N]
    key_bias = torch.zeros(b, 1, 1, p + max_new_tokens, dtype=dtype, device=prompt_ids.device)
    key_bias[:, 0, 0, :p].masked_fill_(prompt_mask == 0, float("-inf"))
    position = positions[:, -1:]  # [B, 1]
    running = torch.ones(b, dtype=torch.bool, device=prompt_ids.device)
    tokens = []
    for step in range(max_new_tokens):
        scores = logits.float()  # [B, V]
        if penalty:
            scores = penalty(sequence[:, :p + step], scores)
        if step < min_new_tokens:
            scores[:, eos] = float("-inf")
        scores = warpers(prompt_ids, scores)  # the warpers ignore input_ids
        new = scores.argmax(dim=-1) if greedy else torch.multinomial(torch.softmax(scores, dim=-1), num_samples=1).squeeze(1)
        new = torch.where(running, new, pad_token_id)  # [B]
        tokens.append(new)
        running &= ~torch.isin(new, eos)
        if step == max_new_tokens - 1 or not bool(running.any()):
            break
        if penalty:
            sequence[:, p + step] = new
        position = position + 1
        # Finished rows skip the per-token operators: their logits are ignored, as generate ignores them.
        logits = forward(w, [Segment(new.unsqueeze(1), position, key_bias[..., :cache.length + 1], kv=cache,
                                     real=_padded(running.unsqueeze(1)))])[0][0][:, -1]
    return torch.stack(tokens, dim=1)
