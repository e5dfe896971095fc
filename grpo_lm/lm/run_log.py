"""What a run writes as it goes: the per-step metrics row (its names fixed, TRL's where the concept is the same), its
aggregation over ``logging_steps``, the logged and printed completions, and the held-out lines of the log.

:class:`RunLog` writes only on the main process; it computes from a step's gathered batch and is told the counters, so it
holds no training state of its own beyond the rows not yet written.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from transformers import PreTrainedTokenizerBase

from grpo_lm.config import GRPOConfig
from grpo_lm.lm.chat import render_prompts
from grpo_lm.lm.generation import Rollout
from grpo_lm.lm.scoring import add_metrics
from grpo_lm.outputs import JsonlWriter, plot_training_curves, write_json
from grpo_lm.trackers import Tracker

if TYPE_CHECKING:  # for the type alone: the round is the trainer's, and evaluation (below the rounds) imports this module
    from grpo_lm.lm.rounds import Round


def frac_pos_adv_incorrect(advantages: torch.Tensor, correct: torch.Tensor) -> float | None:
    """Fraction of incorrect completions that got a positive advantage (None if none was incorrect).

    This is the pathology of group-relative baselines under graded rewards: a wrong answer that
    beats its group's mean is reinforced. CoRPO (``corpo_threshold``) drives it to 0.
    """
    wrong = correct.to(advantages.device) == 0
    if not wrong.any():
        return None
    return float((advantages[wrong] > 0).float().mean())


def sample_std(values: torch.Tensor) -> float | None:
    """The Bessel-corrected std of a 1-D tensor, as TRL's ``nanstd`` logs it (None for fewer than two values)."""
    return float(values.std(unbiased=True)) if len(values) > 1 else None


def frac_reward_zero_std(rewards: torch.Tensor, group_size: int, *, per_group: bool) -> float:
    """TRL's ``frac_reward_zero_std``: the fraction of samples whose std (their group's, or with ``per_group`` False the
    batch's) is zero within ``torch.isclose``; abstentions (NaN) are left out, and a group with one scored sample has no std."""
    scored = ~rewards.isnan()
    if not per_group:
        return float(scored.sum() > 1 and bool(torch.isclose(rewards[scored].std(), torch.zeros(()))))
    grouped, members = rewards.view(-1, group_size), scored.view(-1, group_size)
    zero = [bool(m.sum() > 1 and torch.isclose(r[m].std(), torch.zeros(()))) for r, m in zip(grouped, members)]
    return sum(zero) / len(zero)


def terminated_lengths(lengths: torch.Tensor, clipped: torch.Tensor) -> dict[str, float]:
    """TRL's ``completions/{mean,min,max}_terminated_length``: over the completions that ended with an EOS (not ``clipped``);
    0 for each where none did, as TRL.

    >>> terminated_lengths(torch.tensor([3, 8, 5]), torch.tensor([False, True, False]))["completions/max_terminated_length"]
    5.0
    """
    ended = lengths[~clipped.to(lengths.device)].float()
    ended = ended if len(ended) else torch.zeros(1)
    return {"completions/mean_terminated_length": float(ended.mean()), "completions/min_terminated_length": float(ended.min()),
            "completions/max_terminated_length": float(ended.max())}


LAST_VALUE = ("step", "completions_sampled", "num_tokens", "epoch", "learning_rate", "grad_norm")
"""Metrics a row spanning several steps (logging_steps) gives at its last step instead of averaging: counters, and what
Trainer logs of the last update alone."""
def group_metrics(batch: Mapping[str, Any], cfg: GRPOConfig, *, has_answers: bool, group_size: int | None = None) -> dict[str, Any]:
    """Sampled groups' statistics as TRL logs them, names TRL's: the mean and sample std of the scored rewards, accuracy and
    (given advantages) frac_pos_adv_incorrect, episodes' turns, each function's mean and std, frac_reward_zero_std and the
    completions' lengths. ``batch``: ``rewards`` [B] (NaN: every function abstained), ``per_func``, ``correct``, ``lengths``,
    ``clipped``, and maybe ``advantages`` and ``episode_stats``; ``group_size`` defaults to num_generations."""
    rewards = batch["rewards"]
    scored = rewards[~rewards.isnan()]
    lengths = batch["lengths"]  # before mask_truncated_completions, so they describe what was sampled
    row: dict[str, Any] = {"reward": float(scored.mean()) if len(scored) else None, "reward_std": sample_std(scored)}
    if has_answers:
        row["accuracy"] = float(batch["correct"].mean())
        if "advantages" in batch:
            row["frac_pos_adv_incorrect"] = frac_pos_adv_incorrect(batch["advantages"], batch["correct"])
    if "episode_stats" in batch:
        means = batch["episode_stats"].mean(dim=0).tolist()
        row.update({"turns/mean": means[0], "tool_calls/mean": means[1], "tool_errors/mean": means[2]})
    for name, values in batch["per_func"].items():
        v = torch.tensor([x for x in values if x is not None], dtype=torch.float32)
        row[f"rewards/{name}/mean"] = float(v.mean()) if len(v) else None
        row[f"rewards/{name}/std"] = sample_std(v)
    per_group = cfg.scale_rewards != "batch" and cfg.multi_objective_aggregation == "sum_then_normalize"
    row.update({
        "frac_reward_zero_std": frac_reward_zero_std(rewards, group_size or cfg.num_generations, per_group=per_group),
        "completions/mean_length": float(lengths.mean()),
        "completions/min_length": float(lengths.min()),
        "completions/max_length": float(lengths.max()),
        "completions/clipped_ratio": float(batch["clipped"].float().mean()),
        **terminated_lengths(lengths, batch["clipped"]),
    })
    return row


def fmt(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.3f}"


class RunLog:
    """metrics.jsonl, completions.jsonl, the tracker and the log lines of one LM run.

    Args:
        cfg: the run's config (logging and completion options, group size).
        output_dir: the run's directory.
        tokenizer: renders a prompt as the model saw it, for the printed completions.
        reward_names: the reward functions, in their order.
        has_answers: whether the data has answers (accuracy and correctness are reported).
        own_rewards: whether the user chose the rewards (then they lead the held-out lines, before accuracy).
        is_main: only the main process writes.
        log: where log lines go.
    """

    def __init__(self, cfg: GRPOConfig, output_dir: Path, tokenizer: PreTrainedTokenizerBase, reward_names: Sequence[str], *,
                 has_answers: bool, own_rewards: bool, is_main: bool, log: Callable[..., Any]) -> None:
        self.cfg, self.output_dir, self.tokenizer, self.reward_names = cfg, output_dir, tokenizer, list(reward_names)
        self.has_answers, self.own_rewards, self.is_main, self.log = has_answers, own_rewards, is_main, log
        self.metrics = JsonlWriter(output_dir / "metrics.jsonl")
        self.completions_log = JsonlWriter(output_dir / "completions.jsonl")
        self.tracker = Tracker()  # report_to's, started by the trainer's train()
        self._unlogged: list[dict[str, Any]] = []  # metrics rows of the steps since the last written one (logging_steps)
        self.round_row: dict[str, Any] = {}  # the row of the latest round's first step, which holds its rewards
        self.on_write: Callable[[dict[str, Any]], Any] = lambda row: None  # told each row written, on every process (callbacks' on_log)

    def step_metrics(self, batch: dict[str, Any] | None, losses: dict[str, Any], *, step: int, completions_sampled: int,
                     num_tokens: int, epoch: float, step_time: float, peak_mb: float) -> dict[str, Any]:
        """The per-step row of metrics.jsonl (names as TRL's where the concept is the same): the optimizer step's and, given the
        gathered ``batch`` of the round it sampled (the round's first step), the round's, with what the reward functions gave
        ``log_metric`` under their names. ``losses`` are the update's (:meth:`grpo_lm.lm.update.Updater.optimize`: its
        ``learning_rate`` and ``grad_norm`` too), ``epoch`` the train prompts drawn so far over the train split's (Trainer's
        fractional ``state.epoch``), and ``peak_mb`` the step's peak memory over the processes."""
        row: dict[str, Any] = {"step": step, "completions_sampled": completions_sampled, "num_tokens": num_tokens}
        if batch is not None:
            row.update(group_metrics(batch, self.cfg, has_answers=self.has_answers), **batch["sampling_stats"])
            add_metrics(row, batch.get("reward_metrics", {}))
            self.round_row = dict(row)
        row.update({**losses, "epoch": epoch, "step_time": step_time, "memory/peak_mb": peak_mb})
        return row

    def progress(self, row: Mapping[str, Any], last_eval: Mapping[str, Any]) -> dict[str, str]:
        """The progress bar's figures after a step: its round's reward, and its accuracy and the latest held-out score where there
        are."""
        row = {**self.round_row, **row}
        if not self.cfg.evaluates:
            return {"reward": f"{row['reward']:.3f}"}
        if self.has_answers:
            return {"reward": f"{row['reward']:.3f}", "acc": f"{row['accuracy']:.2f}", "eval_acc": f"{last_eval.get('accuracy', 0.0):.2f}"}
        return {"reward": f"{row['reward']:.3f}", "eval_reward": f"{last_eval.get('reward_mean', 0.0):.3f}"}

    def add(self, row: dict[str, Any]) -> None:
        """A step's row, written with the others since the last one by write_metrics."""
        self._unlogged.append(row)

    def write_metrics(self, step: int) -> None:
        """Write the steps since the last row as one row of metrics.jsonl (and the tracker): each metric's mean over them,
        the counters, held-out scores, learning rate and gradient norm as they stand at the last one (:data:`LAST_VALUE`, as
        Trainer logs the last update's), and memory's peak; a round's metrics are in the row of its first step alone. Only the
        main process writes; every process's ``on_write`` is told the row."""
        rows, self._unlogged = self._unlogged, []
        if not rows:
            return
        row: dict[str, Any] = {}
        for r in rows:  # every key of the steps (a round's rewards are in its first step's row only), its last value
            row.update(r)
        for key in row:
            values = [r[key] for r in rows if isinstance(r.get(key), (int, float))]
            if key in LAST_VALUE or key.startswith("eval/") or len(values) < 2:
                continue
            row[key] = max(values) if key == "memory/peak_mb" else sum(values) / len(values)
        if self.is_main:
            self.metrics.write(row)
            self.tracker.log(row, step=step)
        self.on_write(row)

    def completion_rows(self, batch: dict[str, Any], rollout: Rollout, n: int, step: int) -> list[dict[str, Any]]:
        """``n`` completions of this process's batch, two per group from the first groups (so several prompts show, each beside a
        sibling to compare its advantage with), with their prompt, answer, rewards, the reward functions' ``log_extra`` columns
        and advantage."""
        g = self.cfg.num_generations
        groups = len(rollout.texts) // g
        per_group = max(1, min(g, -(-n // max(1, min(groups, n // 2)))))  # ceil(n / groups shown)
        picked = [k * g + j for k in range(groups) for j in range(per_group)][:n]
        rows = []
        for i in picked:
            row = {"step": step, "prompt": batch["prompts"][i], "completion": rollout.texts[i]}
            if "turns" in batch:  # an episode: the whole transcript, and its turns marked model or environment
                row.update(completion="".join(t["text"] for t in batch["turns"][i]), turns=batch["turns"][i])
            if self.has_answers:
                row["answer"] = batch["columns"]["answer"][i]
            row.update({f"rewards/{k}": v[i] for k, v in batch["per_func"].items()})
            row.update({k: v[i] for k, v in batch.get("reward_extra", {}).items()})
            reward = float(batch["rewards"][i])
            row.update(reward=None if math.isnan(reward) else reward, advantage=float(batch["advantages"][i]))  # None: all abstained
            if self.has_answers:
                row["correct"] = bool(batch["correct"][i])
            rows.append(row)
        return rows

    def round_completions(self, rnd: Round, step: int, *, printing: bool, finished: bool) -> None:
        """A round's completions after one of its steps, each at most once: printed (log_completions) at a logging step, and
        written to completions.jsonl at the first step, every log_completions_steps-th step and the last."""
        cfg = self.cfg
        if cfg.log_completions and printing and not rnd.completions_printed:
            self.print_completions(rnd.batch, rnd.rollout, step)
            rnd.completions_printed = True
        if cfg.log_completions_steps and not rnd.completions_logged and (step % cfg.log_completions_steps == 0 or step == 1 or finished):
            self.log_completions(rnd.batch, rnd.rollout, step)  # the main process's rows: the round's first shard
            rnd.completions_logged = True

    def log_completions(self, batch: dict[str, Any], rollout: Rollout, step: int) -> None:
        """completions.jsonl and the tracker's table: ``num_completions_to_log`` rows of this process's batch."""
        rows = self.completion_rows(batch, rollout, self.cfg.num_completions_to_log, step)
        for row in rows:
            self.completions_log.write(row)
        self.tracker.log_completions(rows, step=step)

    def print_completions(self, batch: dict[str, Any], rollout: Rollout, step: int) -> None:
        """log_completions (TRL's console table): one line per completion, its prompt as the model saw it."""
        rows = self.completion_rows(batch, rollout, self.cfg.num_completions_to_print or len(rollout.texts), step)
        self.log(f"completions at step {step}:")
        for row in rows:
            prompt = render_prompts(self.tokenizer, [row["prompt"]], self.cfg.chat_template_kwargs)[0]
            rewards = " ".join(f"{k[len('rewards/'):]}={v:.3g}" for k, v in row.items() if k.startswith("rewards/") and v is not None)
            self.log(f"  {prompt!r} -> {row['completion']!r}  {rewards}  advantage={row['advantage']:+.3f}")

    @property
    def headline_metric(self) -> str:
        """The held-out score the logs lead with: the user's own rewards' weighted sum (``reward_mean``) where the run optimises
        reward functions the user chose, else exact-match accuracy where the data has answers, else the mean reward."""
        return "accuracy" if self.has_answers and not self.own_rewards else "reward_mean"

    def scores_text(self, scores: Mapping[str, Any]) -> str:
        """Held-out scores as the first log line gives them, what the run optimises first: the headline metric for a built-in
        task or the default reward; each of the user's rewards, then exact-match accuracy, otherwise."""
        if not self.own_rewards:
            return f"{self.headline_metric.removesuffix('_mean')} {fmt(scores.get(self.headline_metric))}"
        text = "rewards " + ", ".join(f"{name} {fmt(scores.get(f'rewards/{name}/mean'))}" for name in self.reward_names)
        return text + (f"; accuracy (exact match) {fmt(scores.get('accuracy'))}" if self.has_answers else "")

    @staticmethod
    def last_scores(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any] | None:
        """The held-out scores of the last metrics row that has them (its ``eval/`` keys, unprefixed), or None."""
        return next(({k[len("eval/"):]: v for k, v in r.items() if k.startswith("eval/")}
                     for r in reversed(rows) if any(k.startswith("eval/") for k in r)), None)

    def write_summary(self, summary: dict[str, Any], rows: list[dict[str, Any]], title: str) -> None:
        """summary.json, the training-curves plot and the run's last log line (main process)."""
        write_json(self.output_dir / "summary.json", summary)
        plot_training_curves(rows, self.output_dir / "training_curves.png", initial_eval=summary["initial_eval"], title=title,
                             rewards_first=self.own_rewards)
        done = (f"{summary['steps']} steps, {summary['completions_sampled']} completions, {summary['wall_seconds']:.0f} s. "
                f"Outputs in {self.output_dir}/")
        self.log(self.final_line(rows, summary["initial_eval"], summary["final_eval"], summary["num_eval_prompts"], done))

    def final_line(self, rows: list[dict[str, Any]], initial_eval: dict[str, Any] | None, final_eval: dict[str, Any] | None,
                   n: int, done: str) -> str:
        """The run's last log line: the held-out scores before and after (what the run optimises first, as scores_text),
        or, without a held-out evaluation, the training batch's first and last metrics rows; ``done`` ends it."""
        if initial_eval is None or final_eval is None:
            rounds = [r for r in rows if "reward" in r]  # the rows that hold a round's rewards
            first, last = (rounds[0], rounds[-1]) if rounds else ({}, {})
            batch = ", ".join(f"{name} {fmt(first.get(f'rewards/{name}/mean'))} -> {fmt(last.get(f'rewards/{name}/mean'))}"
                              for name in self.reward_names) or f"reward {fmt(first.get('reward'))} -> {fmt(last.get('reward'))}"
            return (f"No held-out evaluation (eval_strategy no; set eval_strategy or num_eval_prompts for one); training batch "
                    f"{batch} (first -> last metrics row); {done}")
        optimised = ", ".join(f"{name} {fmt(initial_eval.get(f'rewards/{name}/mean'))} -> {fmt(final_eval.get(f'rewards/{name}/mean'))}"
                              for name in self.reward_names)
        if not self.reward_names:  # an environment's own reward, with no reward function beside it
            optimised = f"environment {fmt(initial_eval.get('reward_mean'))} -> {fmt(final_eval.get('reward_mean'))}"
        for key in ("turns/mean", "tool_calls/mean"):  # an episode's length and tool use, where episodes ran
            if key in final_eval:
                optimised += f", {key.removesuffix('/mean').replace('_', ' ')} {fmt(initial_eval.get(key))} -> {fmt(final_eval[key])}"
        before, after = initial_eval.get("accuracy"), final_eval.get("accuracy")
        # Accuracy's gain in points, and for a small evaluation how noisy the figure is.
        gain = (f"{100 * (after - before):+.1f} pp, " + (f"SE {math.sqrt(after * (1 - after) / n):.3f}, " if n < 100 else "")
                if self.has_answers else "")
        if self.own_rewards:  # the user's rewards first, each before and after; exact-match accuracy after them
            accuracy = (f"; accuracy (exact match) {before:.3f} -> {after:.3f} ({gain}{n} prompts, greedy)" if self.has_answers
                        else f" ({n} prompts, greedy)")
            return f"Held-out rewards {optimised}{accuracy}; {done}"
        metric = self.headline_metric
        before, after = initial_eval[metric], final_eval[metric]
        return (f"Held-out {metric.removesuffix('_mean')}: initial {before:.3f} -> final {after:.3f} "
                f"({gain if metric == 'accuracy' else ''}{n} prompts, greedy); rewards {optimised}; {done}")
