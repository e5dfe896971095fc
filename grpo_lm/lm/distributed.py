"""Data parallel for the LM trainer: which process samples which prompts, and what the processes share.

A generation round's ``prompts_per_step`` prompts are cut, in order, into its K = steps_per_generation /
gradient_accumulation_steps optimizer steps' blocks (1 by default), and each block into num_processes x
gradient_accumulation_steps *shards* of whole groups; of each block, process p samples, scores and backpropagates shards
p*A ... p*A + A - 1 (A = gradient_accumulation_steps), one forward/backward per shard. So a group
never spans two processes, and a shard is the same set of prompts whether one process takes all
of a block's shards in turn or each process takes one.

What the processes exchange, and why:

* **Rewards, before any group statistic.** Each process scores its own completions, then the [B]
  rewards of the whole step are gathered in shard order, so batch-level scaling, the EMA baseline
  and every logged statistic see the global batch, identically on every process.
* **Gradients, once per update.** Every loss is normalised by the *global* batch (its sequence and
  token counts), so the step's loss is the sum of the shards' losses. Each process accumulates
  its shards' gradients locally and one all-reduce *sums* them before clipping. DDP's hooks would
  average, and would need every forward to go through its wrapper (the chunked log-prob path
  calls the decoder directly); an explicit sum needs neither.
* **Sampling noise.** With more than one shard, each shard samples under its own seed, drawn from
  (seed, step, shard, round), so its completions do not depend on which process samples it. With
  one shard, sampling draws from the run's RNG stream, as a single-process run always has.

Under FSDP2 (:mod:`grpo_lm.lm.fsdp`) all of this holds, but each process holds a shard of every
parameter, and the gradients are summed by FSDP2's reduce-scatter instead of the all-reduce here.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import torch
from accelerate import Accelerator, PartialState
from accelerate.utils import broadcast_object_list, gather_object


def local_shards(rows: list[Any], num_processes: int, process_index: int, accumulation_steps: int,
                 parts: int = 1) -> list[tuple[int, list[Any]]]:
    """This process's shards of one generation round's ``rows``, as (global shard index, rows) pairs, its ``parts`` optimizer
    steps' shards one after the other.

    >>> local_shards(list("abcdefgh"), num_processes=2, process_index=1, accumulation_steps=2)
    [(2, ['e', 'f']), (3, ['g', 'h'])]
    >>> local_shards(list("abcdefgh"), num_processes=2, process_index=1, accumulation_steps=1, parts=2)
    [(1, ['c', 'd']), (3, ['g', 'h'])]
    """
    per_part = num_processes * accumulation_steps
    if len(rows) % (per_part * parts):
        raise ValueError(f"{len(rows)} rows do not split into {per_part * parts} shards")
    size = len(rows) // (per_part * parts)
    first = process_index * accumulation_steps
    return [(k, rows[k * size:(k + 1) * size]) for j in range(parts) for k in range(j * per_part + first, j * per_part + first + accumulation_steps)]


def shard_seed(seed: int, step: int, shard: int, round_: int = 0) -> int:
    """The sampling seed of one shard in one step (and dynamic-sampling round): distinct, and a pure function of its inputs."""
    return int(torch.randint(2**62, (1,), generator=torch.Generator().manual_seed(
        ((seed * 1_000_003 + step) * 10_007 + shard) * 101 + round_)).item())


@contextlib.contextmanager
def seeded_sampling(seed: int | None, device: torch.device) -> Iterator[None]:
    """Run the block under ``seed`` without disturbing the run's RNG stream; ``seed=None`` leaves the stream as it is."""
    if seed is None:
        yield
        return
    devices = [device] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices):
        torch.manual_seed(seed)
        yield


def gather_tensor(accelerator: Accelerator, t: torch.Tensor) -> torch.Tensor:
    """Concatenate every process's ``t`` (dim 0) in process order; the same tensor when alone."""
    if accelerator.num_processes == 1:
        return t
    return accelerator.gather(t.to(accelerator.device).contiguous()).to(t.device)


def gather_list(accelerator: Accelerator, values: list[Any]) -> list[Any]:
    """Concatenate every process's list of picklable values in process order."""
    return values if accelerator.num_processes == 1 else gather_object(values)


def sum_over_processes(accelerator: Accelerator, values: dict[str, float]) -> dict[str, float]:
    """Each value summed over the processes (one collective for the whole dict)."""
    if accelerator.num_processes == 1 or not values:
        return values
    t = accelerator.reduce(torch.tensor(list(values.values()), dtype=torch.float64, device=accelerator.device), reduction="sum")
    return dict(zip(values, t.tolist()))


def mean_over_processes(accelerator: Accelerator, values: dict[str, list[float]]) -> dict[str, float]:
    """Each name's mean over every process's values (a name may be missing on some), in sorted order of the names."""
    names = sorted(set(gather_list(accelerator, list(values))))
    sums = sum_over_processes(accelerator, {f"{part}:{name}": float(sum(values.get(name, [])) if part == "sum" else len(values.get(name, [])))
                                            for name in names for part in ("sum", "count")})
    return {name: sums[f"sum:{name}"] / sums[f"count:{name}"] for name in names}


def max_over_processes(accelerator: Accelerator, value: float) -> float:
    if accelerator.num_processes == 1:
        return value
    return float(gather_tensor(accelerator, torch.tensor([value], dtype=torch.float64)).max())


def any_process(accelerator: Accelerator, flag: bool) -> bool:
    """Whether ``flag`` is true on any process: how a decision one process makes (stop, skip) becomes everyone's."""
    return max_over_processes(accelerator, float(flag)) > 0


def from_main_process(state: PartialState, value: Any) -> Any:
    """The main process's ``value``, on every process (callable before the Accelerator exists)."""
    if state.num_processes == 1:
        return value
    box = [value]
    broadcast_object_list(box, from_process=0)
    return box[0]


def all_reduce_gradients(accelerator: Accelerator, params: list[torch.nn.Parameter]) -> None:
    """Sum the gradients of ``params`` over the processes, in place, as one flat buffer.

    A parameter without a gradient on this process counts as zeros, so every process sends a
    buffer of the same layout.
    """
    if accelerator.num_processes == 1:
        return
    grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
    flat = accelerator.reduce(torch.cat([g.reshape(-1) for g in grads]), reduction="sum")
    offset = 0
    for p, g in zip(params, grads):
        n = g.numel()
        p.grad = flat[offset:offset + n].view_as(p).to(p.dtype)
        offset += n
