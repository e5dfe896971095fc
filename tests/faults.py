"""Fault injection shared by the LM and classic failure tests: a policy loss that turns NaN on cue."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import torch


def nan_loss(out: Any) -> Any:
    return dataclasses.replace(out, loss=out.loss * float("nan"))


def nan_gradient(out: Any, logp: torch.Tensor) -> Any:
    # The value stays finite (sqrt(0) = 0) but its gradient is inf * 0 = NaN: a fault only the gradient shows.
    return dataclasses.replace(out, loss=out.loss + torch.sqrt((logp * 0).sum()))


def broken_policy_loss(real: Callable[..., Any], kind: str, from_call: int = 1) -> Callable[..., Any]:
    """``real`` (a policy_loss), made non-finite in its loss or its gradient from its ``from_call``-th call on."""
    calls: list[int] = []

    def policy_loss(logp: torch.Tensor, *args: Any, **kwargs: Any) -> Any:
        out = real(logp, *args, **kwargs)
        calls.append(1)
        if len(calls) < from_call:
            return out
        return nan_loss(out) if kind == "loss" else nan_gradient(out, logp)

    return policy_loss
