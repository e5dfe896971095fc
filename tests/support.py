"""What several test files share: a free port, a silent logger, output-dir snapshots, waiting on a child run,
a reward that crashes a run once (and the crash-then-resume it is for), a policy loss that
turns NaN on cue, and scoring a rollout with its gradients to compare two ways of computing them."""

from __future__ import annotations

import contextlib
import dataclasses
import socket
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import torch

from grpo_lm.errors import RewardFunctionError
from grpo_lm.lm.generation import Rollout
from grpo_lm.lm.logprobs import token_logprobs
from reward_fns.registry import REWARD_FUNCS, register

CRASHED: list[bool] = []  # clear it before a run that should crash at step 3


def free_port() -> str:
    """A TCP port free on this machine now, for a launcher's rendezvous: concurrent test runs then do not meet."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return str(s.getsockname()[1])


def quiet(*_args: object) -> None:
    pass


def write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def snapshot(root: Path) -> dict[str, tuple[bytes, int] | None]:
    """Every file (bytes and mtime) and folder under ``root``, to show that a refused run touched nothing."""
    return {str(p.relative_to(root)): (p.read_bytes(), p.stat().st_mtime_ns) if p.is_file() else None for p in sorted(root.rglob("*"))}


def wait_until(condition: Callable[[], bool], proc: subprocess.Popen, log: Path, timeout: float = 120.0) -> None:
    """Poll ``condition`` while the child run lives; fail with its log if it ends first, or on timeout."""
    deadline = time.monotonic() + timeout
    while not condition():
        assert proc.poll() is None, f"the run ended first:\n{log.read_text()}"
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


if "test_crash_at_step_3" not in REWARD_FUNCS:

    @register("test_crash_at_step_3")
    def crash_at_step_3(prompts, completions, completion_ids=None, *, trainer_state, **kwargs):
        """Zero reward, but raises the first time a round is sampled at step 3 or later after CRASHED was cleared: a run that dies
        mid-way (at step 3 when every step samples; with num_iterations 2, at step 4)."""
        if trainer_state.global_step >= 3 and not CRASHED:
            CRASHED.append(True)
            raise RuntimeError("simulated crash")
        return [0.0] * len(completions)


def crash_at_step_3_then_resume(cfg: Any) -> None:
    """Train ``cfg`` (a GRPOConfig whose rewards include test_crash_at_step_3) until it dies at step 3, then resume it to the end."""
    from grpo_lm.lm.trainer import GRPOTrainer

    CRASHED.clear()
    with pytest.raises(RewardFunctionError, match="simulated crash"):
        GRPOTrainer(args=cfg, log=quiet).train()
    cfg.resume = True
    GRPOTrainer(args=cfg, log=quiet).train()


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


def scores_and_grads(model: Any, r: Rollout, **kwargs: Any) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
    """A rollout's log-probs and entropies at temperature 0.7, and every parameter's gradient of the masked log-prob sum."""
    model.zero_grad()
    logp, entropy = token_logprobs(model, r.prompt_ids, r.prompt_mask, r.completion_ids, r.completion_mask, temperature=0.7,
                                   with_entropy=True, **kwargs)
    (logp * r.completion_mask).sum().backward()
    return logp.detach(), entropy, {n: p.grad.clone() for n, p in model.named_parameters()}


@contextlib.contextmanager
def largest_saved(last_dim: int) -> Iterator[list[int]]:
    """Within the block, record the elements of every tensor with ``last_dim`` as its last dimension that autograd keeps for the
    backward; ``max()`` of the yielded list (which starts at 0) is the largest such tensor."""
    sizes = [0]

    def pack(t: torch.Tensor) -> torch.Tensor:
        if t.dim() and t.shape[-1] == last_dim:
            sizes.append(t.numel())
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        yield sizes


def assert_same_scores(a: tuple, b: tuple, mask: torch.Tensor) -> None:
    """Two :func:`scores_and_grads` results agree on the real tokens (atol 1e-5) and in every gradient (rtol 1e-4)."""
    (logp_a, entropy_a, grads_a), (logp_b, entropy_b, grads_b) = a, b
    m = mask.bool()
    assert torch.allclose(logp_a[m], logp_b[m], atol=1e-5) and torch.allclose(entropy_a[m], entropy_b[m], atol=1e-5)
    for name, grad in grads_a.items():
        assert torch.allclose(grad, grads_b[name], atol=1e-5, rtol=1e-4), name


OLD_DEFAULTS: dict[str, Any] = dict(loss_type="grpo", lr_scheduler_type="constant_with_warmup", logging_steps=1, save_total_limit=2,
                                    use_bias_correction_kl=False, max_completion_length=8, seed=0)
"""The project's defaults before they became TRL's (the built-in tasks' preset now keeps them), for the tests written against them
on their own data; a test's own values go on top."""


def old_default_flags() -> list[str]:
    """:data:`OLD_DEFAULTS` as command-line flags, for a ``grpo-lm train`` on a dataset (which takes no preset)."""
    return [token for key, value in OLD_DEFAULTS.items() for token in (f"--{key}", str(value).lower() if isinstance(value, bool) else str(value))]
