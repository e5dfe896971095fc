"""A generation round's buffer: its completions, cut into the optimizer steps that train on them, ``num_iterations`` passes.

TRL 1.20's GRPOTrainer samples ``generation_batch_size`` completions at once, keeps them (``_buffered_inputs``) and trains
``steps_per_generation`` accumulation steps on slices of them, and that ``num_iterations`` times over, before it samples
again. Here a round is ``prompts_per_step`` prompts, its completions cut in order into ``parts_per_round`` =
steps_per_generation / gradient_accumulation_steps blocks of whole groups (:func:`grpo_lm.lm.distributed.local_shards`), each
block one optimizer step of ``gradient_accumulation_steps`` shards; the passes take the blocks in order, pass after pass, as
TRL's micro-step i takes slice i mod steps_per_generation. The advantages are the whole round's (its groups' statistics), and
the old log-probs are taken once, before the round's first update, where the round takes more than one optimizer step.

One difference from TRL, on purpose: TRL shuffles the round's rows before slicing them, so an optimizer step mixes rows of
many groups; here each step takes whole groups, in order (reg_grpo standardises within a group, and the same seed does not
give TRL's samples anyway). Checkpoints are taken at the end of a round (:meth:`grpo_lm.lm.trainer.GRPOTrainer.train`), so a
resumed run starts with a fresh round, as the uninterrupted run does there.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from grpo_lm.lm.generation import Rollout
from grpo_lm.lm.update import Updater


@dataclass
class Part:
    """One optimizer step's rows of a round, on this process: what :meth:`grpo_lm.lm.update.Updater.optimize` takes."""

    rollout: Rollout
    advantages: torch.Tensor
    """[b] the round's advantages of these rows."""
    shards: list[slice]
    """The step's accumulation shards, as rows of ``rollout``."""
    old: torch.Tensor | None
    """[b, T] the old policy's log-probs, None on-policy (a round of one optimizer step)."""
    ref: torch.Tensor | None
    """[b, T] the reference's log-probs, None without a KL term."""


class Round:
    """A sampled, scored round (this process's ``rollout`` and the whole round's ``batch``) and the optimizer steps left on it.

    Args:
        rollout: this process's completions of the round.
        batch: :meth:`grpo_lm.lm.rollouts.Sampler.generate_and_score`'s batch (``advantages``, ``local``, ``shards``, ...).
        updater: takes the round's old and reference log-probs, once.
        parts: optimizer steps per pass over the round (each on 1/parts of its groups).
        iterations: passes over the round (num_iterations).
    """

    def __init__(self, rollout: Rollout, batch: dict[str, Any], updater: Updater, *, parts: int, iterations: int) -> None:
        self.rollout, self.batch, self.parts, self.size = rollout, batch, parts, parts * iterations
        self.advantages = batch["advantages"][batch["local"]].to(rollout.completion_ids.device)  # [b] this process's rows
        self.shards: list[slice] = batch["shards"]
        if len(self.shards) % parts:
            raise ValueError(f"{len(self.shards)} shards do not split into {parts} optimizer steps")
        self.old, self.ref = updater.prepare(rollout, self.shards, off_policy=self.size > 1)
        self.taken = 0  # optimizer steps taken on the round so far
        self.completions_logged = self.completions_printed = False  # each round's completions are written and printed once

    @property
    def done(self) -> bool:
        """Whether every optimizer step of the round has been taken: the next step samples a new round."""
        return self.taken >= self.size

    @property
    def first(self) -> bool:
        """Whether the step just taken is the round's first, the one whose metrics row holds the round's rewards."""
        return self.taken == 1

    def next(self) -> Part:
        """The next optimizer step's rows: block ``taken mod parts`` of the round."""
        assert not self.done
        per = len(self.shards) // self.parts
        block = self.shards[(self.taken % self.parts) * per:(self.taken % self.parts + 1) * per]
        self.taken += 1
        if self.parts == 1:
            return Part(self.rollout, self.advantages, self.shards, self.old, self.ref)
        rows = slice(block[0].start, block[-1].stop)

        def cut(t: torch.Tensor | None) -> torch.Tensor | None:
            return None if t is None else t[rows]

        return Part(self.rollout.rows(rows), self.advantages[rows], [slice(s.start - rows.start, s.stop - rows.start) for s in block],
                    cut(self.old), cut(self.ref))
