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
  builds its mask once, and samples the way ``generate`` does (:func:`decode`).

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
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from peft import PeftModel
from peft.tuners.lora import Linear as LoraLinear
from torch import nn
from transformers import LlamaForCausalLM, MistralForCausalLM, PreTrainedModel, Qwen2ForCausalLM, Qwen3ForCausalLM
from transformers.generation.logits_process import LogitsProcessorList, TemperatureLogitsWarper, TopKLogitsWarper, TopPLogitsWarper

COVERED = (LlamaForCausalLM, MistralForCausalLM, Qwen2ForCausalLM, Qwen3ForCausalLM)
"""The decoder classes this module runs: one block, with or without biases and per-head q/k norms."""
STATIC_ROPE = ("default", "linear", "llama3", "yarn")  # inv_freq fixed at init; "dynamic" and "longrope" change it with length
PLAIN_GENERATION = {  # generation_config fields whose non-default values would make generate() differ from decode()
    "repetition_penalty": (None, 1.0), "no_repeat_ngram_size": (None, 0), "encoder_repetition_penalty": (None, 1.0),
    "bad_words_ids": (None,), "suppress_tokens": (None,), "begin_suppress_tokens": (None,), "forced_bos_token_id": (None,),
    "forced_eos_token_id": (None,), "sequence_bias": (None,), "min_p": (None,), "typical_p": (None, 1.0),
    "epsilon_cutoff": (None, 0.0), "eta_cutoff": (None, 0.0), "exponential_decay_length_penalty": (None,),
    "renormalize_logits": (None, False), "min_length": (None, 0), "watermarking_config": (None,),
}


def decoder_of(model: PreTrainedModel | PeftModel) -> PreTrainedModel:
    """The decoder itself: a peft model's base model (whose projections carry the adapter), else the model."""
    return model.get_base_model() if isinstance(model, PeftModel) else model


def adapter_reason(m: nn.Module) -> str | None:
    """Why the projection ``m`` is neither a plain ``nn.Linear`` nor a LoRA adapter that :func:`projection` covers (None when it is)."""
    if type(m) is nn.Linear:
        return None
    if type(m) is not LoraLinear or type(m.base_layer) is not nn.Linear:
        return "a projection is not a plain nn.Linear or a peft LoRA adapter on one (a quantised layer?)"
    if len(m.active_adapters) > 1:
        return f"{len(m.active_adapters)} LoRA adapters active at once"
    name = m.active_adapters[0]
    dropout = m.lora_dropout[name]
    if isinstance(dropout, nn.Dropout) and dropout.p > 0:
        return f"lora_dropout {dropout.p} (the fast forward has no dropout; lora_dropout 0 runs here)"
    if m.use_dora.get(name) or getattr(m, "lora_bias", {}).get(name) or m.fan_in_fan_out:
        return "a DoRA, LoRA-bias or fan_in_fan_out adapter"
    return None


def unsupported_reason(model: PreTrainedModel | PeftModel) -> str | None:
    """Why this module cannot run ``model`` (None when it can)."""
    model = decoder_of(model)
    if type(model) not in COVERED:
        return f"{type(model).__name__} is not one of {', '.join(c.__name__ for c in COVERED)}"
    cfg = model.config
    windows = [getattr(layer.self_attn, "sliding_window", None) for layer in model.model.layers]
    if any(w is not None for w in windows) or (type(model) is MistralForCausalLM and cfg.sliding_window is not None):
        return "a sliding attention window (the fast forward attends to every earlier token)"
    if getattr(cfg, "attention_dropout", 0.0):
        return f"attention_dropout {cfg.attention_dropout} (the fast forward has no dropout)"
    if cfg.hidden_act != "silu" or getattr(cfg, "pretraining_tp", 1) != 1:
        return f"hidden_act {cfg.hidden_act} / pretraining_tp {getattr(cfg, 'pretraining_tp', 1)}"
    rope_type = getattr(model.model.rotary_emb, "rope_type", "default")
    if rope_type not in STATIC_ROPE:
        return f"rope type '{rope_type}' changes its frequencies with the sequence length"
    attn_parts = ("q_proj", "k_proj", "v_proj", "o_proj")
    linears = [getattr(layer.self_attn, n) for layer in model.model.layers for n in attn_parts]
    linears += [getattr(layer.mlp, n) for layer in model.model.layers for n in ("gate_proj", "up_proj", "down_proj")]
    reason = next((r for r in map(adapter_reason, linears) if r is not None), None)
    if reason is not None:
        return reason
    if type(model.lm_head) is not nn.Linear or model.lm_head.bias is not None:
        return "the output head is not a plain nn.Linear without a bias (an adapter or a quantised layer)"
    gen = model.generation_config
    for name, defaults in PLAIN_GENERATION.items():
        if getattr(gen, name, None) not in defaults:
            return f"generation_config.{name} = {getattr(gen, name)!r}, which only generate() applies"
    return None


@dataclass
class LowRank:
    """A low-rank path added to a projection's output: ``F.linear(F.linear(x, a), b)``, b already scaled by alpha / r."""

    a: torch.Tensor
    """[R, in]: the adapters' A matrices, stacked (R = the sum of their ranks)."""
    b: torch.Tensor
    """[out, R]: their B matrices, block-diagonal, each scaled, rows arranged as the fused weight's."""

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return F.linear(F.linear(x, self.a), self.b)  # [n, in] -> [n, R] -> [n, out]


def projection(m: nn.Linear | LoraLinear, merge: bool) -> tuple[torch.Tensor, torch.Tensor | None, tuple[torch.Tensor, torch.Tensor] | None]:
    """The weight [out, in] and bias [out] (or None) that ``m`` applies, and its adapter as (A [r, in], scaling * B [out, r]) or None.

    With ``merge`` (or no active adapter: a plain layer, peft's ``disable_adapter()`` for the frozen reference, or an adapter
    already merged into W), the adapter is folded into the weight, W + scaling B A, and None is returned for it."""
    if type(m) is nn.Linear:
        return m.weight, m.bias, None
    base = m.base_layer
    if m.disable_adapters or m.merged:
        return base.weight, base.bias, None
    name = m.active_adapters[0]
    a, b, scaling = m.lora_A[name].weight, m.lora_B[name].weight, m.scaling[name]
    if merge:  # B [out, r] @ A [r, in]; under autograd the gradients reach A and B through this product, W (frozen) gets none
        return torch.addmm(base.weight, b, a, alpha=scaling), base.bias, None
    return base.weight, base.bias, (a, b * scaling)


def low_rank(parts: list[tuple[torch.Tensor, torch.Tensor, tuple | None]], arrange: list | None = None) -> LowRank | None:
    """The adapters of fused projections (``parts`` as :func:`projection` returns them) as one :class:`LowRank`, or None if none has one.
    ``arrange`` maps each part's B [out, r] to its rows' place in the fused weight (the q/k pairing and scale)."""
    if all(lr is None for _, _, lr in parts):
        return None
    a_parts, b_parts = [], []
    for j, (w, _, lr) in enumerate(parts):
        a, b = lr if lr is not None else (w.new_zeros(0, w.shape[1]), w.new_zeros(w.shape[0], 0))
        a_parts.append(a)
        b_parts.append(arrange[j](b) if arrange else b)
    return LowRank(torch.cat(a_parts), torch.block_diag(*b_parts))


@dataclass
class Layer:
    """One decoder block's parameters, fused: q, k and v rows paired for the complex rotary, q scaled by 1/sqrt(hd)."""

    norm1: torch.Tensor
    """[D] input RMSNorm weight."""
    qkv: torch.Tensor
    """[(H + 2 KV) hd, D]: q (scaled unless q_norm carries the scale), k, v."""
    qkv_bias: torch.Tensor | None
    """[(H + 2 KV) hd], arranged as qkv, or None."""
    qkv_lora: LowRank | None
    """q, k and v's LoRA adapters, rows arranged as qkv, when they train unmerged; else None."""
    q_norm: torch.Tensor | None
    """[hd] per-head RMSNorm weight of q (Qwen3), paired and scaled, or None."""
    k_norm: torch.Tensor | None
    """[hd] per-head RMSNorm weight of k (Qwen3), paired, or None."""
    o: torch.Tensor
    """[D, H hd] output projection."""
    o_bias: torch.Tensor | None
    o_lora: LowRank | None
    norm2: torch.Tensor
    """[D] post-attention RMSNorm weight."""
    gate_up: torch.Tensor | tuple[torch.Tensor, torch.Tensor]
    """[2 I, D]: gate, then up; under autograd the two [I, D] weights, which :class:`ConcatLinear` concatenates."""
    gate_up_bias: torch.Tensor | None
    gate_up_lora: LowRank | None
    down: torch.Tensor
    """[D, I]."""
    down_bias: torch.Tensor | None


@dataclass
class Weights:
    """The model's parameters arranged for :func:`forward`; build with :func:`weights` once per call (training) or per rollout."""

    embed: torch.Tensor
    """[V, D] token embeddings."""
    layers: list[Layer]
    """The decoder blocks."""
    norm: torch.Tensor
    """[D] final norm weight."""
    head: torch.Tensor
    """[V, D] output head."""
    inv_freq: torch.Tensor
    """[hd / 2] rotary frequencies (float32), in the paired order."""
    rope_scale: float
    """The rotary embedding's attention scaling (1 except for yarn and longrope)."""
    heads: int
    """H, query heads."""
    kv_heads: int
    """KV, key/value heads (H / KV queries share each)."""
    head_dim: int
    """hd, the width of one head."""
    eps: float
    """The RMSNorm epsilon."""


def weights(model: PreTrainedModel | PeftModel) -> Weights:
    """Gather and fuse the model's parameters (differentiable: gradients reach the model's own tensors, or a LoRA adapter's)."""
    training = torch.is_grad_enabled() and any(p.requires_grad for p in model.parameters())
    model = decoder_of(model)
    cfg = model.config
    heads, kv_heads = cfg.num_attention_heads, cfg.num_key_value_heads
    head_dim = getattr(cfg, "head_dim", None) or cfg.hidden_size // heads
    half = head_dim // 2
    # Row order within a head: (0, half), (1, half + 1), ... so that dims 2i, 2i + 1 rotate together.
    paired = torch.stack([torch.arange(half), torch.arange(half) + half], dim=1).flatten().to(model.lm_head.weight.device)

    def pair_rows(w: torch.Tensor, n: int) -> torch.Tensor:  # [n hd, ...] or [n hd]
        return w.view(n, head_dim, -1)[:, paired].reshape(n * head_dim, *w.shape[1:])

    def fused(q: tuple, k: tuple, v: tuple, scale: float, part: int) -> torch.Tensor | None:  # q, k, v as projection() gives them
        ts = [q[part], k[part], v[part]]  # part 0: weights, 1: biases
        if all(t is None for t in ts):
            return None
        qt, kt, vt = (t if t is not None else w.new_zeros(w.shape[0]) for t, (w, _, _) in zip(ts, (q, k, v)))
        return torch.cat([pair_rows(qt, heads) * scale, pair_rows(kt, kv_heads), vt])

    def cat_bias(*ps: tuple) -> torch.Tensor | None:
        return None if all(b is None for _, b, _ in ps) else torch.cat([b if b is not None else w.new_zeros(w.shape[0]) for w, b, _ in ps])

    layers = []
    for layer in model.model.layers:
        attn, mlp = layer.self_attn, layer.mlp
        # Under autograd the adapters stay unmerged (no dense weight gradient), but down_proj's, whose input SwiGLUDown keeps inside.
        q, k, v, o = (projection(getattr(attn, n), merge=not training) for n in ("q_proj", "k_proj", "v_proj", "o_proj"))
        gate, up = (projection(getattr(mlp, n), merge=not training) for n in ("gate_proj", "up_proj"))
        down = projection(mlp.down_proj, merge=True)
        q_norm, k_norm = getattr(attn, "q_norm", None), getattr(attn, "k_norm", None)
        # A per-head norm after the projection would undo a scale folded into it, so the scale moves into the norm's weight.
        scale = 1.0 if q_norm is not None else attn.scaling
        layers.append(Layer(
            norm1=layer.input_layernorm.weight,
            qkv=fused(q, k, v, scale, 0),  # type: ignore[arg-type]
            qkv_bias=fused(q, k, v, scale, 1),
            qkv_lora=low_rank([q, k, v], [lambda b, scale=scale: pair_rows(b, heads) * scale, lambda b: pair_rows(b, kv_heads), lambda b: b]),
            q_norm=None if q_norm is None else q_norm.weight[paired] * attn.scaling,
            k_norm=None if k_norm is None else k_norm.weight[paired],
            o=o[0], o_bias=o[1], o_lora=low_rank([o]), norm2=layer.post_attention_layernorm.weight,
            gate_up=(gate[0], up[0]) if training else torch.cat([gate[0], up[0]]),
            gate_up_bias=cat_bias(gate, up), gate_up_lora=low_rank([gate, up]),
            down=down[0], down_bias=down[1]))
    rotary = model.model.rotary_emb
    return Weights(model.model.embed_tokens.weight, layers, model.model.norm.weight, model.lm_head.weight,
                   rotary.inv_freq.float(), float(rotary.attention_scaling), heads, kv_heads, head_dim, cfg.rms_norm_eps)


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


def _softmax_last(scores: torch.Tensor) -> torch.Tensor:
    """softmax(scores, dim=-1) in float32, as four operators: exp(s - max), then divided by its sum in place."""
    x = scores.float()
    p = x - x.amax(dim=-1, keepdim=True)  # a new tensor, whatever the input's dtype
    p.exp_()
    return p.div_(p.sum(dim=-1, keepdim=True))


class KeySoftmax(torch.autograd.Function):
    """:func:`_softmax_last` under autograd, saving only its output: d/ds = p * (g - sum(g * p)), three operators."""

    @staticmethod
    def forward(ctx: Any, scores: torch.Tensor) -> torch.Tensor:
        p = _softmax_last(scores)
        ctx.save_for_backward(p)
        ctx.dtype = scores.dtype
        return p

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> torch.Tensor:
        (p,) = ctx.saved_tensors
        gp = grad * p  # [..., K]
        return torch.addcmul(gp, p, gp.sum(dim=-1, keepdim=True), value=-1).to(ctx.dtype)


SHORT_KEYS = 16
"""Below this many keys, :func:`key_softmax` on a CPU is written out rather than torch's kernel."""


def key_softmax(scores: torch.Tensor) -> torch.Tensor:
    """Attention weights [..., K] in float32 from scores over K keys (every row has a finite score: a query sees itself).

    torch's CPU softmax runs a scalar loop over rows shorter than one 16-float vector, so below
    :data:`SHORT_KEYS` keys four vectorised operators are faster (measured on [128, 4, 8, K], 2
    threads: 296 against 97 us at K = 8, 477 against 83 at 14); from 16 keys on, torch's kernel is the
    faster (39 against 77 us at 16, 172 against 208 at 128). A short prompt and completion, as in the
    benchmarks, stay below it.
    """
    if scores.device.type != "cpu" or scores.shape[-1] >= SHORT_KEYS:
        return torch.softmax(scores, dim=-1, dtype=torch.float32)
    return KeySoftmax.apply(scores) if torch.is_grad_enabled() and scores.requires_grad else _softmax_last(scores)


class ConcatLinear(torch.autograd.Function):
    """``F.linear(x, cat([w1, w2]), bias)`` that saves w1 and w2 themselves, not their concatenation, for the backward pass.

    Autograd's own ``cat`` keeps the [2 I, D] copy alive from the forward to the backward pass of
    its block: 35 MB a layer at Qwen2.5-0.5B's width. Concatenating again in the backward pass costs
    one copy of the weights and keeps the backward at two matmuls.
    """

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor, w1: torch.Tensor, w2: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        ctx.save_for_backward(x, w1, w2)
        ctx.has_bias = bias is not None
        return F.linear(x, torch.cat([w1, w2]), bias)  # [n, I1 + I2]

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        x, w1, w2 = ctx.saved_tensors
        # Under bfloat16 autocast the forward's matmul ran in the autocast dtype, the gradient's; so does the backward's,
        # and each gradient returns in its input's dtype, as autocast's own casts would give it.
        dtype = grad.dtype
        grad_x = (grad @ torch.cat([w1, w2]).to(dtype)).to(x.dtype) if ctx.needs_input_grad[0] else None  # [n, D]
        grad_w = (grad.t() @ x.to(dtype)).to(w1.dtype) if ctx.needs_input_grad[1] or ctx.needs_input_grad[2] else None  # [I1 + I2, D]
        gw1, gw2 = grad_w.split([w1.shape[0], w2.shape[0]]) if grad_w is not None else (None, None)
        return grad_x, gw1, gw2, grad.sum(0).to(w1.dtype) if ctx.has_bias and ctx.needs_input_grad[3] else None


class SwiGLUDown(torch.autograd.Function):
    """``F.linear(silu(gate) * up, down, bias)`` for ``gate_up`` = [gate | up], saving only ``gate_up`` for the backward pass.

    Autograd's own ops would keep ``silu(gate)`` (for the product's backward) and the product (for
    ``down``'s weight gradient), two [n, I] tensors a layer besides ``gate_up``, from the forward to
    the backward pass. Both are recomputed here from ``gate_up``, a silu and a product, at
    the point where they are needed; at Qwen2.5-0.5B's width (I = 4,864) that is 39 KB a token a layer.
    """

    @staticmethod
    def forward(ctx: Any, gate_up: torch.Tensor, down: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        ctx.save_for_backward(gate_up, down)
        ctx.has_bias = bias is not None
        gate, up = gate_up.chunk(2, dim=-1)  # [n, I] each
        return F.linear(F.silu(gate) * up, down, bias)  # [n, D]

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        gate_up, down = ctx.saved_tensors
        gate, up = gate_up.chunk(2, dim=-1)  # [n, I] each
        dtype = grad.dtype  # under bfloat16 autocast, the forward's matmul ran in it (see ConcatLinear)
        # Five passes over [n, I], as few as autograd's own backward takes (its four, plus the recomputed silu), each
        # written where it is used: the gradient of [gate | up] is filled in place, with no concatenation after.
        silu = F.silu(gate)
        grad_down = (grad.t() @ (silu * up).to(dtype)).to(down.dtype) if ctx.needs_input_grad[1] else None  # [D, I]
        grad_act = (grad @ down.to(dtype)).to(gate_up.dtype)  # [n, I]
        grad_gate_up = torch.empty_like(gate_up)  # [n, 2I]: d/dgate, then d/dup
        d_gate, d_up = grad_gate_up.chunk(2, dim=-1)
        torch.mul(grad_act, silu, out=d_up)
        torch.mul(grad_act, up, out=d_gate)
        torch.ops.aten.silu_backward.grad_input(d_gate, gate, grad_input=d_gate)  # times silu'(gate), in place
        grad_bias = grad.sum(0).to(down.dtype) if ctx.has_bias and ctx.needs_input_grad[2] else None
        return grad_gate_up, grad_down, grad_bias


def swiglu_down(gate_up: torch.Tensor, down: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """The MLP's output [n, D] from ``gate_up`` [n, 2I]; under autograd through :class:`SwiGLUDown`."""
    if not (torch.is_grad_enabled() and (gate_up.requires_grad or down.requires_grad)):
        gate, up = gate_up.chunk(2, dim=-1)
        return F.linear(F.silu(gate) * up, down, bias)
    return SwiGLUDown.apply(gate_up, down, bias)


class EmbeddingIntoGrad(torch.autograd.Function):
    """``F.embedding(ids, weight)`` whose backward adds the rows' gradients into ``weight.grad`` in place.

    A tied head's gradient is a dense [V, D] tensor and so is a lookup's, and autograd sums the two
    out of place. Here the weight is not an input of the graph node (a 0-element ``anchor`` that
    requires grad is, so that the backward runs; the weight rides in a tuple), so autograd writes the head's gradient into
    ``weight.grad`` as soon as the head's backward is done, and this backward, the last one, puts
    the rows into it with ``index_add_``. If ``weight.grad`` is still None (an untied embedding), a
    zero one is made for them, which is what the dense backward would have built. The sum is the
    same either way; only the peak differs. Gradients taken with ``torch.autograd.grad`` would miss
    these rows, so the trainer uses ``backward()``.
    """

    @staticmethod
    def forward(ctx: Any, ids: torch.Tensor, anchor: torch.Tensor, holder: tuple[torch.Tensor]) -> torch.Tensor:
        ctx.save_for_backward(ids)
        ctx.weight = holder[0]
        return F.embedding(ids, holder[0])  # [n, D]

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[None, None, None]:
        (ids,) = ctx.saved_tensors
        weight = ctx.weight
        if weight.grad is None:
            weight.grad = torch.zeros_like(weight)
        weight.grad.index_add_(0, ids, grad.to(weight.dtype))
        return None, None, None


def embed(ids: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """The rows ``ids`` [n] of ``weight`` [V, D]; under autograd through :class:`EmbeddingIntoGrad`."""
    if not (torch.is_grad_enabled() and weight.requires_grad):
        return F.embedding(ids, weight)
    # Wrapped in a tuple, the weight is no input of the node: only the anchor ties it into the graph.
    return EmbeddingIntoGrad.apply(ids, weight.new_empty(0).requires_grad_(), (weight,))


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
    """The [B, T, V] logits that predict the completion tokens, each group's prompt run once (as ``generation.shared_prompt_logits``).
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
    eos_token_id: int,
    pad_token_id: int,
    greedy: bool = False,
    temperature: float = 1.0,
    top_p: float = 1.0,
    top_k: int = 0,
    group_size: int = 1,
    min_new_tokens: int = 1,
) -> torch.Tensor:
    """New tokens [B, <= max_new_tokens] after the left-padded prompts [B, P], sampled as ``model.generate`` samples them.

    Per step, as in ``generate``: the last logits in float32, EOS forbidden for the first
    ``min_new_tokens`` tokens (at least 1), then temperature, top-k and top-p (transformers' own
    warpers, in generate's order), then softmax and one ``torch.multinomial`` draw per row (or argmax).
    Finished rows get ``pad_token_id`` and skip the per-token operators, and the loop stops once
    every row has its EOS. So under one seed the tokens are generate's, up to float rounding in the
    logits. ``positions`` [B, P] are the prompts' position ids. With ``group_size`` G > 1 the
    prompts must come in runs of G equal rows; each distinct prompt is prefilled once and its cache
    written G times.
    """
    w = weights(model)
    b, p = prompt_ids.shape
    dtype = w.embed.dtype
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
    warpers = LogitsProcessorList()
    if not greedy:
        if temperature != 1.0:
            warpers.append(TemperatureLogitsWarper(temperature))
        if top_k:
            warpers.append(TopKLogitsWarper(top_k))
        if top_p < 1.0:
            warpers.append(TopPLogitsWarper(top_p))
    # Every generated position is a real key; the prompts keep their padding masked. [B, 1, 1, P + N]
    key_bias = torch.zeros(b, 1, 1, p + max_new_tokens, dtype=dtype, device=prompt_ids.device)
    key_bias[:, 0, 0, :p].masked_fill_(prompt_mask == 0, float("-inf"))
    position = positions[:, -1:]  # [B, 1]
    running = torch.ones(b, dtype=torch.bool, device=prompt_ids.device)
    tokens = []
    for step in range(max_new_tokens):
        scores = logits.float()  # [B, V]
        if step < min_new_tokens:
            scores[:, eos_token_id] = float("-inf")
        scores = warpers(prompt_ids, scores)  # the warpers ignore input_ids
        new = scores.argmax(dim=-1) if greedy else torch.multinomial(torch.softmax(scores, dim=-1), num_samples=1).squeeze(1)
        new = torch.where(running, new, pad_token_id)  # [B]
        tokens.append(new)
        running &= new != eos_token_id
        if step == max_new_tokens - 1 or not bool(running.any()):
            break
        position = position + 1
        # Finished rows skip the per-token operators: their logits are ignored, as generate ignores them.
        logits = forward(w, [Segment(new.unsqueeze(1), position, key_bias[..., :cache.length + 1], kv=cache,
                                     real=_padded(running.unsqueeze(1)))])[0][0][:, -1]
    return torch.stack(tokens, dim=1)
