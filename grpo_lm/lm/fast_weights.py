"""What :mod:`grpo_lm.lm.fast_decoder` covers, and the parameters it runs on.

:func:`unsupported_reason` names why a model cannot run there (None when it can): one of the four :data:`COVERED`
classes, with ``nn.Linear`` projections (or peft LoRA adapters on them), silu, no dropout or sliding window, and a rotary
table that does not depend on the sequence length. :func:`generation_reason` names why sampling, alone, cannot: a
``generate`` keyword, or a field of the checkpoint's generation config, that only ``generate`` applies.
:func:`weights` gathers and fuses the model's own tensors into :class:`Weights`: q, k and v concatenated, their rows
paired for the complex rotary multiply, the 1/sqrt(d) scale folded into q (or into Qwen3's q norm), gate and up
concatenated. It is differentiable, so gradients land on the model's own parameters.

A LoRA adapter (:func:`projection`) is merged once per call without gradients, W + (alpha / r) B A. Under autograd,
q/k/v, o and gate/up keep W frozen and add the low-rank path (x A^T) B^T (:class:`LowRank`, the adapters of a fused
projection side by side, B block-diagonal and arranged as the fused rows), so no dense [out, in] weight gradient is
formed; ``down_proj``, whose input lives only inside the SwiGLU kernel, is merged inside autograd instead.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from peft import PeftModel
from peft.tuners.lora import Linear as LoraLinear
from torch import nn
from transformers import LlamaForCausalLM, MistralForCausalLM, PreTrainedModel, Qwen2ForCausalLM, Qwen3ForCausalLM

COVERED = (LlamaForCausalLM, MistralForCausalLM, Qwen2ForCausalLM, Qwen3ForCausalLM)
"""The decoder classes this module runs: one block, with or without biases and per-head q/k norms."""


STATIC_ROPE = ("default", "linear", "llama3", "yarn")  # inv_freq fixed at init; "dynamic" and "longrope" change it with length


PLAIN_GENERATION = {  # generation_config fields whose other values would make generate() differ from decode()
    "no_repeat_ngram_size": (None, 0), "encoder_repetition_penalty": (None, 1.0),
    "bad_words_ids": (None,), "suppress_tokens": (None,), "begin_suppress_tokens": (None,), "forced_bos_token_id": (None,),
    "forced_eos_token_id": (None,), "sequence_bias": (None,), "typical_p": (None, 1.0), "top_h": (None,),
    "epsilon_cutoff": (None, 0.0), "eta_cutoff": (None, 0.0), "exponential_decay_length_penalty": (None,), "guidance_scale": (None, 1.0),
    "renormalize_logits": (None, False), "min_length": (None, 0), "watermarking_config": (None,),
}


DECODE_APPLIES = ("temperature", "top_k", "top_p", "min_p", "repetition_penalty", "min_new_tokens")
"""The generate keywords that fast_decoder's ``decode`` applies itself, with transformers' own processors in generate's order."""


def generation_reason(generation_config: Any, keywords: Mapping[str, Any]) -> str | None:
    """Why ``decode`` cannot sample what ``generate`` samples given these sampling ``keywords`` (None when it can).

    ``generate`` takes each unset value from the checkpoint's ``generation_config`` and the keywords win over it. So
    ``decode`` matches it when every keyword it does not apply itself (:data:`DECODE_APPLIES`) is at a value that changes
    nothing (None, or its value in :data:`PLAIN_GENERATION`), and so is every field of the checkpoint's config that no
    keyword overrides. A checkpoint's ``repetition_penalty`` is always overridden (TRL's 1.0 is passed explicitly), and its
    ``min_p``, which TRL's unset ``min_p`` leaves in force, is applied by ``decode`` too.
    """
    for name, value in keywords.items():
        if name not in DECODE_APPLIES and value is not None and value not in PLAIN_GENERATION.get(name, ()):
            return f"generation_kwargs {name} = {value!r}, which only generate() applies"
    for name, plain in PLAIN_GENERATION.items():
        if name not in keywords and getattr(generation_config, name, None) not in plain:
            return f"generation_config.{name} = {getattr(generation_config, name)!r}, which only generate() applies"
    return None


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
