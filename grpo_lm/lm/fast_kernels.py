"""The custom autograd operators of :mod:`grpo_lm.lm.fast_decoder`, each the same function as the plain torch code it
replaces (tests compare values and gradients), with less memory or fewer operators on a CPU:

* :class:`ConcatLinear`: one matmul with two weights concatenated on the fly, in the forward and again in the backward,
  rather than a concatenated copy kept alive between the two;
* :class:`SwiGLUDown`: the SwiGLU MLP's down projection, keeping only [gate | up] for the backward pass and recomputing
  ``silu(gate)`` and the product there;
* :class:`EmbeddingIntoGrad`: the embedding lookup, whose backward adds into the weight's own ``.grad`` instead of
  building a second dense [V, D] gradient beside a tied head's;
* :func:`key_softmax`: the attention softmax, written out over fewer than :data:`SHORT_KEYS` keys.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F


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
