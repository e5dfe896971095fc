"""The optimizer steps of GRPO: per-token log-probs under the policy and the reference, and one optimizer update over
micro-batches, through the shared loss (:func:`grpo_lm.losses.policy_loss`).

:class:`Updater` owns the optimizer, the scheduler and the run of skipped non-finite updates (``nonfinite_streak``);
it takes a generation round's old and reference log-probs once (``prepare``), is then handed each optimizer step's rows
of the round and their advantages (:mod:`grpo_lm.lm.rounds` cuts them) and returns the loss statistics. It never samples.

It also holds the objective variants' run state: the entropy coefficient of ``use_adaptive_entropy`` and the entropy its
control last measured (both checkpointed), and, with ``sync_ref_model``, the reference it mixes the policy into (saved
whole in the trainer state, since a resumed run could not rebuild it). ``top_entropy_quantile`` takes its threshold from a
no-grad scoring pass over the optimizer step's rows before its update, over every process's completion tokens, so it is the same
whatever ``micro_batch_size``, ``gradient_accumulation_steps`` and the number of processes (TRL takes it over one
accumulation step's rows of all processes: the same on one process without accumulation).
"""

from __future__ import annotations

import contextlib
import math
import re
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch
from accelerate import Accelerator
from transformers import get_scheduler

from grpo_lm.checkpoints import last_checkpoint_note, load_scheduler_state
from grpo_lm.config import GRPOConfig
from grpo_lm.errors import ConfigError, NonFiniteLossError
from grpo_lm.lm import distributed as dist
from grpo_lm.lm import fsdp
from grpo_lm.lm.generation import Rollout
from grpo_lm.lm.logprobs import token_logprobs
from grpo_lm.loss_variants import (
    adapted_entropy_coef,
    applied_entropy_coef,
    entropy_bonus,
    entropy_threshold,
    high_entropy_mask,
    mix_reference_,
)
from grpo_lm.losses import policy_loss
from grpo_lm.trainer_config import parse_optim_args


class Updater:
    """The optimiser side of :class:`grpo_lm.lm.trainer.GRPOTrainer`.

    Args:
        cfg: the run's config (loss, clipping, KL and micro-batch options).
        accelerator: the run's processes: gradient sums and the device.
        model: the policy (sharded under FSDP2, a peft model under LoRA).
        ref_model: the frozen reference, or None (beta 0, or LoRA's adapter switched off).
        optimizer, scheduler: over ``trainable``, the parameters that train.
        autocast: a fresh autocast context (bf16, or disabled) per call.
        sharded: whether FSDP2 shards the model.
        fast: whether scoring runs through fast_decoder.
        prompt_group_size: rows that share one prompt forward.
        episodes: whether the rollouts are episodes, whose transcript ``max_transcript_length`` caps (TRL's multi-turn
            ``max_completion_length``): then it is dr_grpo's constant, else ``max_completion_length``.
    """

    def __init__(self, cfg: GRPOConfig, accelerator: Accelerator, model: Any, ref_model: Any, optimizer: torch.optim.Optimizer,
                 scheduler: Any, trainable: list[torch.nn.Parameter], autocast: Callable[[], contextlib.AbstractContextManager[Any]],
                 *, sharded: bool, fast: bool, prompt_group_size: int, episodes: bool = False) -> None:
        self.cfg, self.accelerator, self.model, self.ref_model = cfg, accelerator, model, ref_model
        self.optimizer, self.scheduler, self.trainable, self.autocast = optimizer, scheduler, trainable, autocast
        self.sharded, self.fast, self.prompt_group_size = sharded, fast, prompt_group_size
        self.completion_cap = cfg.max_transcript_length if episodes else cfg.max_completion_length  # the completion's length cap
        self.nonfinite_streak = 0  # optimizer updates skipped in a row for a NaN or inf loss or gradient
        self.entropy_coef = cfg.entropy_coef  # moves after each update under use_adaptive_entropy
        self.last_entropy = math.inf  # the mean entropy the adaptive control last measured; inf: none yet, so no bonus

    def state_dict(self) -> dict[str, Any]:
        """What a checkpoint keeps of the update beside the optimizer (whose state FSDP2 shards): the schedule, the streak, the
        entropy control, and with ``sync_ref_model`` the reference's weights."""
        state = {"scheduler": self.scheduler.state_dict(), "nonfinite_streak": self.nonfinite_streak,
                 "entropy_coef": self.entropy_coef, "last_entropy": self.last_entropy}
        if self.cfg.sync_ref_model:
            state["ref_model"] = {k: v.detach().cpu().clone() for k, v in self.ref_model.state_dict().items()}
        return state

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        load_scheduler_state(self.scheduler, state["scheduler"])
        self.nonfinite_streak = state["nonfinite_streak"]
        # A checkpoint from before these options carries neither: the run's starting values stand.
        self.entropy_coef = state.get("entropy_coef", self.entropy_coef)
        self.last_entropy = state.get("last_entropy", self.last_entropy)
        if self.cfg.sync_ref_model and "ref_model" in state:
            self.ref_model.load_state_dict(state["ref_model"])

    def micro_batches(self, rollout: Rollout, shards: list[slice] | None = None) -> list[slice]:
        """The forward/backward passes over ``shards`` (default: all rows as one): each shard, in pieces of ``micro_batch_size``."""
        b_local = rollout.completion_ids.shape[0]
        mb = self.cfg.micro_batch_size or b_local
        return [slice(s, min(s + mb, sh.stop)) for sh in (shards or [slice(0, b_local)]) for s in range(sh.start, sh.stop, mb)]

    @torch.no_grad()
    def prepare(self, rollout: Rollout, shards: list[slice] | None = None, *,
                off_policy: bool) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """A generation round's log-probs [b, T] of this process's rows, taken before its first update: the old policy's where the
        round takes more than one optimizer step (``off_policy``; on-policy the old policy *is* the current one, ratio
        exp(logp - logp.detach()) = 1, so there is nothing to take), and the reference's where beta > 0."""
        slices = self.micro_batches(rollout, shards)
        old = torch.cat([self.logprobs(self.model, rollout, sl)[0] for sl in slices]) if off_policy else None
        return old, self.reference_logprobs(rollout, slices) if self.cfg.beta > 0 else None

    def optimize(self, rollout: Rollout, advantages: torch.Tensor, shards: list[slice] | None = None, *, old: torch.Tensor | None = None,
                 ref: torch.Tensor | None = None) -> dict[str, float]:
        """One optimizer step on this process's rows of it (one part of a generation round); returns the loss statistics.

        ``advantages`` [b] are this process's rows; ``shards`` (default: one) its accumulation
        steps, each one forward/backward (or several, of ``micro_batch_size``). The loss is
        normalised by the whole optimizer step's sequences and tokens, over all processes, so the shards'
        losses sum to the step's and the gradients are summed, not averaged. ``old`` [b, T] are the round's
        old log-probs of these rows (:meth:`prepare`; None: on-policy) and ``ref`` the reference's (None: taken here where beta > 0).

        An update whose loss or gradient norm is NaN or inf is skipped, scheduler included, as
        with a mixed-precision overflow: one bad batch must not write NaN into every parameter.
        ``nonfinite_skipped`` counts the skipped updates and ``nonfinite_streak`` the run of them.
        """
        cfg, acc = self.cfg, self.accelerator
        b = rollout.completion_ids.shape[0] * acc.num_processes
        slices = self.micro_batches(rollout, shards)
        n_tokens = int(dist.sum_over_processes(acc, {"n": float(rollout.completion_mask.sum())})["n"])
        if ref is None and cfg.beta > 0:
            ref = self.prepare(rollout, shards, off_policy=False)[1]
        bonus = cfg.entropy_coef != 0 or cfg.use_adaptive_entropy  # TRL's: adaptive keeps the bonus on at coefficient 0 too
        totals: dict[str, float] = {"loss": 0.0, "approx_kl": 0.0, "kl": 0.0, "entropy": 0.0, "grad_norm": 0.0, "nonfinite_skipped": 0.0}
        # The clip fractions and the loss types' own statistics, (sum, count) as "name" and "name#n", pooled over the step.
        variant: dict[str, float] = {}
        seq_low, seq_high = [], []  # each sequence's clipped fractions [b_sl], for clip_ratio/low_min and high_max
        if bonus:
            totals.update({"policy_loss": 0.0, "entropy_coef": 0.0})
        policy = self.model
        if not policy.training:  # transformers' train() walks every module and its kernel hooks: 2 ms a call on the tiny model
            policy.train()
        finite_loss = True
        entropy_mask = self.high_entropy_masks(rollout, slices) if cfg.top_entropy_quantile < 1 else None  # [b, T] bool
        acting = rollout.completion_mask if entropy_mask is None else rollout.completion_mask * entropy_mask  # the bonus's tokens
        n_acting = dist.sum_over_processes(acc, {"n": float(acting.sum())})["n"] if bonus else 0.0
        coef = applied_entropy_coef(self.entropy_coef, self.last_entropy, cfg.entropy_target, cfg.use_adaptive_entropy)
        window = [0.0, 0.0]  # sum of entropy over the acting tokens, and their count, of this update
        for sl in slices:
            logp, entropy = self.logprobs(policy, rollout, sl, with_entropy=True, entropy_grad=bonus)
            out = policy_loss(
                logp, old[sl] if old is not None else logp.detach(), advantages[sl], rollout.completion_mask[sl],
                loss_type=cfg.loss_type, epsilon=cfg.epsilon, epsilon_high=cfg.epsilon_high, beta=cfg.beta,
                importance_sampling_level=cfg.importance_sampling_level, group_size=cfg.num_generations,
                ref_logp=ref[sl] if ref is not None else None, max_completion_length=self.completion_cap,
                num_sequences=b, num_tokens=n_tokens, bias_correction_kl=cfg.use_bias_correction_kl, delta=cfg.delta,
                sapo_temperatures=(cfg.sapo_temperature_pos, cfg.sapo_temperature_neg),
                vespo_shape=(cfg.vespo_k_pos, cfg.vespo_lambda_pos, cfg.vespo_k_neg, cfg.vespo_lambda_neg),
                off_policy_threshold=cfg.off_policy_mask_threshold, entropy_mask=entropy_mask[sl] if entropy_mask is not None else None,
            )
            loss = out.loss
            assert entropy is not None
            if bonus:
                loss = loss - coef * entropy_bonus(entropy, acting[sl], n_acting)  # TRL's L_policy - coef * H
                window[0] += float((entropy.detach() * acting[sl]).sum())
                window[1] += float(acting[sl].sum())
                totals["policy_loss"] += float(out.loss.detach())
            finite_loss = finite_loss and bool(torch.isfinite(loss.detach()))
            acc.backward(loss)
            clips = {"clip_ratio/low_mean": (out.clip_low * out.clip_count, out.clip_count),
                     "clip_ratio/high_mean": (out.clip_high * out.clip_count, out.clip_count),
                     "clip_ratio/region_mean": (out.clip_region * out.clip_count, out.clip_count)}
            for name, (total, count) in {**clips, **out.extra}.items():
                variant[name] = variant.get(name, 0.0) + total
                variant[name + "#n"] = variant.get(name + "#n", 0.0) + count
            seq_low.append(out.seq_clip_low)
            seq_high.append(out.seq_clip_high)
            # Token-weighted means over the whole optimizer step.
            w = float(rollout.completion_mask[sl].sum()) / max(n_tokens, 1)
            totals["loss"] += float(loss.detach())
            totals["approx_kl"] += out.approx_kl * w
            totals["kl"] += (out.kl or 0.0) * w
            totals["entropy"] += float((entropy.detach() * rollout.completion_mask[sl].float()).sum()) / max(n_tokens, 1)
        if not self.sharded:
            dist.all_reduce_gradients(acc, self.trainable)
        finite_loss = not dist.any_process(acc, not finite_loss)
        max_norm = cfg.max_grad_norm if cfg.max_grad_norm > 0 else float("inf")
        grad_norm = None
        if finite_loss:
            grad_norm = fsdp.clip_grad_norm(self.trainable, max_norm) if self.sharded else acc.clip_grad_norm_(self.model.parameters(), max_norm)
        grad_norm = float("nan") if grad_norm is None else float(grad_norm)
        # As Trainer logs them: the update's pre-clip norm, and the learning rate it was taken at (before the schedule steps).
        totals["grad_norm"], totals["learning_rate"] = grad_norm, float(self.scheduler.get_last_lr()[0])
        low_min, high_max = clip_extremes(acc, torch.cat(seq_low), torch.cat(seq_high))
        if finite_loss and math.isfinite(grad_norm):
            self.optimizer.step()
            self.scheduler.step()
            self.nonfinite_streak = 0
            if cfg.sync_ref_model and self.scheduler.last_epoch % cfg.ref_model_sync_steps == 0:  # updates taken so far
                mix_reference_(self.ref_model.parameters(), acc.unwrap_model(self.model).parameters(), cfg.ref_model_mixup_alpha)
        else:
            totals["nonfinite_skipped"] = 1.0
            self.nonfinite_streak += 1
        self.optimizer.zero_grad(set_to_none=True)
        if cfg.use_adaptive_entropy:  # the update's mean entropy over every process's acting tokens sets the next coefficient
            measured = dist.sum_over_processes(acc, {"sum": window[0], "n": window[1]})
            self.last_entropy = measured["sum"] / max(measured["n"], 1.0)
            self.entropy_coef = adapted_entropy_coef(self.entropy_coef, self.last_entropy, target=cfg.entropy_target,
                                                     delta=cfg.entropy_coef_delta, coef_min=cfg.entropy_coef_min,
                                                     coef_max=cfg.entropy_coef_max)
        if bonus:
            totals["entropy_coef"] = self.entropy_coef
        # Each process summed its rows' shares of the step's token means; the step's are their sums.
        shared = {k: totals.pop(k) for k in ("loss", "approx_kl", "kl", "entropy", "policy_loss") if k in totals}
        totals.update(dist.sum_over_processes(acc, shared))
        variant = dist.sum_over_processes(acc, variant)
        totals.update({k: variant[k] / max(variant[k + "#n"], 1.0) for k in variant if not k.endswith("#n")})
        for key, value in (("clip_ratio/low_min", low_min), ("clip_ratio/high_max", high_max)):  # None where no sequence had tokens
            totals[key] = value if math.isfinite(value) else None  # type: ignore[assignment]
        if cfg.beta == 0:
            del totals["kl"]
        return totals

    def check_nonfinite(self, step: int, output_dir: Path) -> None:
        """Stop the run once ``max_nonfinite_steps`` updates in a row were skipped; no checkpoint of this state is written, the
        last one is the one to go back to."""
        if self.nonfinite_streak >= self.cfg.max_nonfinite_steps:
            raise NonFiniteLossError(
                f"max_nonfinite_steps: {self.nonfinite_streak} optimizer updates in a row (through step {step}) had a NaN "
                f"or inf loss or gradient and were skipped, so the run stopped; {last_checkpoint_note(output_dir)}. Lower "
                "learning_rate, use dtype float32, or raise max_nonfinite_steps")

    @torch.no_grad()
    def high_entropy_masks(self, rollout: Rollout, slices: list[slice]) -> torch.Tensor:
        """The completion tokens [b, T] (bool) at or above the (1 - top_entropy_quantile) entropy quantile of the step's
        completion tokens on every process, from one no-grad scoring pass over this process's rows."""
        entropy = torch.cat([self.logprobs(self.model, rollout, sl, with_entropy=True)[1] for sl in slices])  # [b, T]
        mask = rollout.completion_mask.bool()
        values = entropy[mask].float()
        acc = self.accelerator
        if acc.num_processes > 1:  # entropies are >= 0, so a negative pad cannot be mistaken for one
            values = dist.gather_tensor(acc, acc.pad_across_processes(values.to(acc.device), dim=0, pad_index=-1.0))
            values = values[values >= 0]
        return high_entropy_mask(entropy, mask, entropy_threshold(values, 1.0 - self.cfg.top_entropy_quantile))

    def logprobs(self, model: Any, rollout: Rollout, sl: slice, with_entropy: bool = False,
                 entropy_grad: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Per-token log-probs [b, T] (and entropies, with their gradient if ``entropy_grad``) of rows ``sl`` under ``model``."""
        def score() -> tuple[torch.Tensor, torch.Tensor | None]:
            with self.autocast():
                # The attention covers an episode's environment tokens too; the loss, KL and entropy take completion_mask alone.
                return token_logprobs(model, rollout.prompt_ids[sl], rollout.prompt_mask[sl], rollout.completion_ids[sl],
                                      rollout.attend_mask[sl], temperature=self.cfg.temperature, with_entropy=with_entropy,
                                      chunk_size=self.cfg.logprob_chunk_size, group_size=self.prompt_group_size, fast=self.fast,
                                      entropy_grad=entropy_grad)

        return fsdp.scoring(model, score) if self.sharded else score()

    @torch.no_grad()
    def reference_logprobs(self, rollout: Rollout, slices: list[slice]) -> torch.Tensor:
        """Log-probs [B, T] under the reference: the frozen copy, or under LoRA the base model (adapter off, eval mode, as the copy)."""
        if self.ref_model is not None:
            return torch.cat([self.logprobs(self.ref_model, rollout, sl)[0] for sl in slices])
        policy = self.accelerator.unwrap_model(self.model)
        was_training = policy.training
        policy.eval()
        try:
            with policy.disable_adapter():
                return torch.cat([self.logprobs(policy, rollout, sl)[0] for sl in slices])
        finally:
            policy.train(was_training)


def clip_extremes(accelerator: Accelerator, seq_low: torch.Tensor, seq_high: torch.Tensor) -> tuple[float, float]:
    """TRL's ``clip_ratio/low_min`` and ``clip_ratio/high_max`` of one update: the least of the sequences' low-clipped
    fractions and the greatest of their high-clipped ones ([b] each, NaN for a sequence with no tokens, which is left out),
    over every process; inf and -inf where no sequence has a value."""
    low, high = seq_low[~seq_low.isnan()], seq_high[~seq_high.isnan()]
    local = torch.tensor([-float(low.min()) if len(low) else -math.inf, float(high.max()) if len(high) else -math.inf], dtype=torch.float64)
    both = dist.gather_tensor(accelerator, local).view(-1, 2).max(dim=0).values  # max of -low_min and of high_max
    return -float(both[0]), float(both[1])


NO_DECAY_PATTERNS = tuple(re.compile(p) for p in (r"bias", r"layernorm", r"rmsnorm", r"(?:^|\.)norm(?:$|\.)", r"_norm(?:$|\.)"))
"""transformers 5's Trainer (``get_decay_parameter_names``): a parameter whose lowercased name matches one of these takes no weight decay."""


def decay_exempt(model: torch.nn.Module) -> set[str]:
    """Names (as ``named_parameters`` gives them) of the parameters that transformers' Trainer leaves out of weight decay:
    those inside an ``nn.LayerNorm`` below ``model``, and those whose lowercased name matches :data:`NO_DECAY_PATTERNS` (a bias,
    a norm's weight: ``input_layernorm``, ``model.norm``, ``q_norm``, ...)."""
    exempt = set()
    for name, _ in model.named_parameters():
        parts = name.split(".")
        in_layer_norm = any(isinstance(model.get_submodule(".".join(parts[:i])), torch.nn.LayerNorm) for i in range(1, len(parts)))
        if in_layer_norm or any(p.search(name.lower()) for p in NO_DECAY_PATTERNS):
            exempt.add(name)
    return exempt


def build_optimizer(cfg: GRPOConfig, model: torch.nn.Module, *, fused: bool,
                    given: tuple[torch.optim.Optimizer | None, Any] = (None, None)) -> tuple[torch.optim.Optimizer, Any]:
    """``optim``'s optimizer (:func:`make_optimizer`; AdamW by default) over ``model``'s trainable parameters and its
    learning-rate schedule over the run's max_steps optimizer steps.

    With ``weight_decay`` > 0 the parameters are in Trainer's two groups: ``weight_decay`` for all but :func:`decay_exempt`'s
    (biases and norm weights), which take none (with 0, one group: the same update). torch's fused AdamW (TRL's default too)
    is one kernel for all tensors: 0.8 ms against 4.3 ms for the built-in model's 38 on this 2-core CPU. FSDP2 keeps the
    for-each kernel (``fused`` False), whose path over its sharded parameters is the tested one. The scheduler stays ours, not
    accelerate's: its wrapper steps once per process per update. ``given`` is Trainer's ``optimizers``
    (:func:`grpo_lm.lm.trl_arguments.optimizers_argument`): the user's optimizer in place of AdamW, and their schedule, or
    without one this schedule over their optimizer.
    """
    optimizer, scheduler = given
    if optimizer is None:
        named = [(name, p) for name, p in model.named_parameters() if p.requires_grad]
        groups: list[dict[str, Any]] = [{"params": [p for _, p in named]}]
        if cfg.weight_decay > 0:
            exempt = decay_exempt(model)
            groups = [g for g in ({"params": [p for n, p in named if n not in exempt]},
                                  {"params": [p for n, p in named if n in exempt], "weight_decay": 0.0}) if g["params"]]
        optimizer = make_optimizer(cfg, groups, fused=fused)
    if scheduler is None:
        try:
            scheduler = get_scheduler(cfg.lr_scheduler_type, optimizer, num_warmup_steps=cfg.num_warmup_updates(),
                                      num_training_steps=cfg.max_steps, scheduler_specific_kwargs=cfg.lr_scheduler_kwargs)
        except TypeError as exc:
            raise ConfigError(f"lr_scheduler_kwargs: {cfg.lr_scheduler_type} does not take them: {exc}") from None
    return optimizer, scheduler


def make_optimizer(cfg: GRPOConfig, params: Any, *, fused: bool) -> torch.optim.Optimizer:
    """``cfg.optim``'s optimizer over ``params`` (tensors or parameter groups), as transformers builds it: AdamW from the
    adam_* options (fused where ``fused``, the for-each kernel under ``adamw_torch``), the others from learning_rate,
    weight_decay and ``optim_args`` (Adafactor with transformers' defaults for a fixed learning rate)."""
    extra = parse_optim_args(cfg.optim_args)
    if cfg.optim.startswith("adamw"):
        return torch.optim.AdamW(params, lr=cfg.learning_rate, weight_decay=cfg.weight_decay, betas=(cfg.adam_beta1, cfg.adam_beta2),
                                 eps=cfg.adam_epsilon, fused=(fused and cfg.optim == "adamw_torch_fused") or None)
    if cfg.optim == "adafactor":
        from transformers.optimization import Adafactor

        cls: Any = Adafactor
        extra = {"scale_parameter": False, "relative_step": False, **extra}
    else:
        cls = {"sgd": torch.optim.SGD, "adagrad": torch.optim.Adagrad, "rmsprop": torch.optim.RMSprop}[cfg.optim]
    try:
        return cls(params, lr=cfg.learning_rate, weight_decay=cfg.weight_decay, **extra)
    except TypeError as exc:
        raise ConfigError(f"optim_args: {cfg.optim} does not take them: {exc}") from None
