"""Generation rounds, as TRL 1.20's generation_batch_size / steps_per_generation: a round samples once and is trained for
steps_per_generation / gradient_accumulation_steps optimizer steps per pass, num_iterations passes; max_steps, saving and the
learning-rate schedule count optimizer steps; checkpoints fall at a round's end and resume step for step. And
num_generations_eval's sampled evaluation beside the greedy one."""

from __future__ import annotations

import json
import os
import signal

import pytest
import torch
from support import OLD_DEFAULTS, quiet
from transformers import AutoModelForCausalLM, TrainerCallback

from grpo_lm.argparsing import parse_args
from grpo_lm.cli import main
from grpo_lm.config import GRPOConfig
from grpo_lm.errors import ConfigError, RewardFunctionError, TrainingInterrupted
from grpo_lm.lm.generation import Rollout
from grpo_lm.lm.rounds import Round
from grpo_lm.lm.trainer import GRPOTrainer
from grpo_lm.outputs import read_jsonl
from reward_fns.registry import REWARD_FUNCS, register

CRASHED: list[bool] = []

if "test_sevens" not in REWARD_FUNCS:

    @register("test_sevens")
    def sevens(prompts, completions, completion_ids=None, **kwargs):
        """Fraction of the completion's characters that are '7' (0 for an empty one)."""
        return [c.count("7") / len(c) if c else 0.0 for c in completions]

if "test_crash_at_step_4" not in REWARD_FUNCS:

    @register("test_crash_at_step_4")
    def crash_at_step_4(prompts, completions, completion_ids=None, *, trainer_state, **kwargs):
        """Zero reward, but raises the first time a round is sampled after 4 optimizer steps (after CRASHED was cleared)."""
        if trainer_state.global_step == 4 and not CRASHED:
            CRASHED.append(True)
            raise RuntimeError("simulated crash")
        return [0.0] * len(completions)


def config(model_dir, data, out, **overrides) -> GRPOConfig:
    """4 prompts x 4 completions a round (16 rows), 2 steps_per_generation (8 rows an optimizer step), mu 2: 4 steps a round."""
    base = {**OLD_DEFAULTS, **dict(model_name_or_path=str(model_dir), dataset_name=str(data), output_dir=str(out), reward_funcs=["test_sevens"],
                num_generations=4, prompts_per_step=4, steps_per_generation=2, num_iterations=2, max_completion_length=4, max_steps=6,
                eval_strategy="no", save_steps=1, save_total_limit=None, log_completions_steps=0, learning_rate=3e-3,
                lr_scheduler_type="linear", warmup_steps=0, seed=0)}
    return GRPOConfig(**{**base, **overrides})


# ------------------------------------------------------------------------------ the options ----
def test_the_round_options_resolve_as_trls():
    cfg = GRPOConfig()  # TRL's default: steps_per_generation is gradient_accumulation_steps, one optimizer step a round
    assert (cfg.steps_per_generation, cfg.generation_batch_size, cfg.parts_per_round, cfg.steps_per_round) == (1, 8, 1, 1)
    assert GRPOConfig(gradient_accumulation_steps=2).steps_per_generation == 2
    # generation_batch_size = per_device_train_batch_size x processes x steps_per_generation, whichever of the two is given.
    cfg = GRPOConfig(per_device_train_batch_size=8, gradient_accumulation_steps=2, steps_per_generation=4, num_iterations=3)
    assert (cfg.generation_batch_size, cfg.prompts_per_step, cfg.parts_per_round, cfg.steps_per_round) == (32, 4, 2, 6)
    assert (GRPOConfig(generation_batch_size=32).steps_per_generation, GRPOConfig(generation_batch_size=32).prompts_per_step) == (4, 4)
    # prompts_per_step is the round: given with steps_per_generation, the batch size per accumulation step follows.
    cfg = GRPOConfig(prompts_per_step=16, steps_per_generation=2)
    assert (cfg.per_device_train_batch_size, cfg.generation_batch_size) == (64, 128)
    # The built-in preset's 16-prompt round, cut into 2 optimizer steps, from Python as from the command line.
    api = GRPOConfig(steps_per_generation=2)
    api.apply_presets()
    assert api == parse_args(GRPOConfig, ["--steps_per_generation", "2"], "grpo-lm train", "")
    assert (api.prompts_per_step, api.per_device_train_batch_size, api.steps_per_round) == (16, 64, 2)
    # Epochs train whole rounds: 10 prompts / 4 a round -> 3 rounds, of 2 parts x 2 passes = 12 optimizer steps.
    cfg = GRPOConfig(prompts_per_step=4, num_generations=4, steps_per_generation=2, num_iterations=2, num_train_epochs=1.0)
    cfg.resolve_max_steps(10)
    assert cfg.max_steps == 12
    # Warm-up and the schedule count optimizer steps, num_iterations no longer multiplies them.
    assert GRPOConfig(max_steps=10, warmup_steps=0.25, num_iterations=2).num_warmup_updates() == 3


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--steps_per_generation", "2", "--generation_batch_size", "256"],
         "generation_batch_size and steps_per_generation: set one of them"),
        (["--prompts_per_step", "3", "--steps_per_generation", "2"],
         "steps_per_generation: the round's 3 prompts do not split into 2 accumulation steps of whole groups; make prompts_per_step a multiple of 2"),
        (["--gradient_accumulation_steps", "2", "--steps_per_generation", "3"],
         "steps_per_generation: makes 3 accumulation step(s) per generation round, not a multiple of gradient_accumulation_steps (2)"),
        (["--generation_batch_size", "20"],
         "generation_batch_size: 20 completions is not a multiple of per_device_train_batch_size (8) x 1 process(es); make it one"),
        (["--per_device_train_batch_size", "4", "--generation_batch_size", "12"],
         "generation_batch_size: 12 completions are not whole groups of num_generations (8); make it a multiple of 8"),
        (["--per_device_train_batch_size", "4", "--generation_batch_size", "16"],
         "generation_batch_size: the round's 2 prompts do not split into 4 accumulation steps of whole groups"),
        (["--steps_per_generation", "0"], "steps_per_generation: must be >= 1, got 0"),
        (["--dynamic_sampling", "true", "--steps_per_generation", "2"], "dynamic_sampling: may keep fewer groups than a round holds"),
        (["--num_generations_eval", "0"], "num_generations_eval: must be >= 1 or null"),
    ],
)
def test_bad_round_options_are_one_line_exit_2_and_write_nothing(tmp_path, capsys, argv, message):
    out = tmp_path / "run"
    assert main(["train", *argv, "--output_dir", str(out)]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and "Traceback" not in err
    assert not out.exists()
    with pytest.raises(ConfigError, match="steps_per_generation"):  # the same rule from Python
        GRPOConfig(prompts_per_step=3, steps_per_generation=2)


# ----------------------------------------------------------------------------- the buffer ----
class FixedLogprobs:
    """An updater stand-in: the round's old and reference log-probs are the row index, so each cut can be read off."""

    def prepare(self, rollout, shards, *, off_policy):
        rows = torch.arange(rollout.completion_ids.shape[0], dtype=torch.float32)[:, None].expand(-1, 3)
        return (rows.clone() if off_policy else None), -rows


def rollout_of(n: int) -> Rollout:
    ids = torch.arange(n)[:, None].expand(-1, 3).clone()
    return Rollout(prompt_ids=ids, prompt_mask=torch.ones_like(ids), completion_ids=ids, completion_mask=torch.ones_like(ids),
                   texts=[str(i) for i in range(n)], clipped=torch.zeros(n, dtype=torch.bool))


def test_a_round_is_cut_into_parts_taken_pass_after_pass():
    # 8 rows in 4 shards of 2 (2 parts x 2 accumulation shards), trained twice over: parts 0, 1, 0, 1.
    batch = {"advantages": torch.arange(8.0) * 10, "local": slice(0, 8), "shards": [slice(i, i + 2) for i in range(0, 8, 2)]}
    rnd = Round(rollout_of(8), batch, FixedLogprobs(), parts=2, iterations=2)
    taken = []
    while not rnd.done:
        part = rnd.next()
        taken.append((part.rollout.texts, part.advantages.tolist(), part.shards, part.old[:, 0].tolist(), part.ref[:, 0].tolist(), rnd.first))
    first, second = (["0", "1", "2", "3"], [0.0, 10.0, 20.0, 30.0], [slice(0, 2), slice(2, 4)], [0.0, 1.0, 2.0, 3.0], [-0.0, -1.0, -2.0, -3.0]), \
                    (["4", "5", "6", "7"], [40.0, 50.0, 60.0, 70.0], [slice(0, 2), slice(2, 4)], [4.0, 5.0, 6.0, 7.0], [-4.0, -5.0, -6.0, -7.0])
    assert taken == [(*first, True), (*second, False), (*first, False), (*second, False)]
    # One optimizer step a round: the whole round, on-policy (no old log-probs).
    whole = Round(rollout_of(8), batch, FixedLogprobs(), parts=1, iterations=1)
    part = whole.next()
    assert part.rollout.texts == [str(i) for i in range(8)] and part.old is None and part.shards == batch["shards"] and whole.done


# ---------------------------------------------------------------------- training by rounds ----
def spy_on(trainer: GRPOTrainer) -> tuple[list, list]:
    """Record each round sampled (its completions) and each optimizer step (its rows and whether old log-probs came with it)."""
    rounds, steps = [], []
    sample, optimize = trainer.sampler.generate_and_score, trainer.updater.optimize

    def sampled(step):
        rollout, batch = sample(step)
        rounds.append((step, rollout.completion_ids.tolist()))
        return rollout, batch

    def optimized(rollout, advantages, shards=None, **logprobs):
        steps.append((rollout.completion_ids.tolist(), logprobs["old"] is not None))
        return optimize(rollout, advantages, shards, **logprobs)

    trainer.sampler.generate_and_score, trainer.updater.optimize = sampled, optimized
    return rounds, steps


def test_rounds_sample_once_per_four_optimizer_steps_and_steps_count_optimizer_steps(tiny_model_dir, sevens_jsonl, tmp_path):
    out = tmp_path / "run"
    trainer = GRPOTrainer(args=config(tiny_model_dir, sevens_jsonl, out), log=quiet)
    rounds, steps = spy_on(trainer)
    assert trainer.train()["steps"] == 6
    # 6 optimizer steps of 4 a round: a full round and the first two steps of a second, sampled after 0 and 4 steps.
    assert [step for step, _ in rounds] == [0, 4] and len(steps) == 6
    first, second = rounds[0][1], rounds[1][1]
    halves = [first[:8], first[8:], first[:8], first[8:], second[:8], second[8:]]
    assert [rows for rows, _ in steps] == halves  # each step half the round's rows, each half twice (num_iterations 2)
    assert all(off_policy for _, off_policy in steps)  # a round of several steps trains against its old log-probs
    rows = read_jsonl(out / "metrics.jsonl")
    assert [r["step"] for r in rows] == [1, 2, 3, 4, 5, 6]
    assert [("reward" in r) for r in rows] == [True, False, False, False, True, False]  # the round's metrics, at its first step
    assert [r["completions_sampled"] for r in rows] == [16, 16, 16, 16, 32, 32]
    # The linear schedule runs over max_steps optimizer steps: step k runs at 3e-3 x (6 - (k - 1)) / 6, logged as Trainer logs it.
    assert [r["learning_rate"] for r in rows] == pytest.approx([3e-3 * (6 - k) / 6 for k in range(6)])
    # The round's first step is on-policy (the old log-probs are its own policy's); once a step has moved the policy, not.
    assert rows[0]["approx_kl"] == 0.0 and max(r["approx_kl"] for r in rows[1:4]) > 1e-3
    # save_steps 1: a save point inside a round waits for its end; the last step (inside the second round) is saved too.
    assert sorted(p.name for p in out.glob("checkpoint-*")) == ["checkpoint-4", "checkpoint-6"]


def test_a_run_killed_in_its_second_round_resumes_step_for_step(tiny_model_dir, sevens_jsonl, tmp_path):
    GRPOTrainer(args=config(tiny_model_dir, sevens_jsonl, tmp_path / "ref"), log=quiet).train()
    out = tmp_path / "resumed"
    cfg = config(tiny_model_dir, sevens_jsonl, out, reward_funcs=["test_sevens", "test_crash_at_step_4"], reward_weights=[1.0, 0.0])
    CRASHED.clear()
    with pytest.raises(RewardFunctionError, match="simulated crash"):  # sampling the second round, after checkpoint-4
        GRPOTrainer(args=cfg, log=quiet).train()
    cfg.resume = True
    GRPOTrainer(args=cfg, log=quiet).train()
    a, b = read_jsonl(tmp_path / "ref" / "metrics.jsonl"), read_jsonl(out / "metrics.jsonl")
    assert [r["step"] for r in b] == [1, 2, 3, 4, 5, 6]
    for ra, rb in zip(a, b):
        for key in ("reward", "loss", "entropy", "approx_kl", "learning_rate"):
            assert ra.get(key) == pytest.approx(rb.get(key), abs=1e-6), (ra["step"], key)
    wa = AutoModelForCausalLM.from_pretrained(tmp_path / "ref" / "final").state_dict()
    wb = AutoModelForCausalLM.from_pretrained(out / "final").state_dict()
    assert all(torch.allclose(wa[k], wb[k], atol=1e-6) for k in wa)


class SaveThenSignal(TrainerCallback):
    """Asks for a save after step 1 and sends this process SIGTERM after step 5, both inside a round of 4 steps."""

    saved: list[int] = []

    def on_step_end(self, args, state, control, **kwargs):
        if state.global_step == 1:
            control.should_save = True
        if state.global_step == 5:
            os.kill(os.getpid(), signal.SIGTERM)

    def on_save(self, args, state, control, **kwargs):
        self.saved.append(state.global_step)


def test_a_save_or_a_signal_inside_a_round_waits_for_its_end(tiny_model_dir, sevens_jsonl, tmp_path):
    out = tmp_path / "run"
    SaveThenSignal.saved.clear()
    trainer = GRPOTrainer(args=config(tiny_model_dir, sevens_jsonl, out, max_steps=20, save_steps=0), callbacks=[SaveThenSignal], log=quiet)
    with pytest.raises(TrainingInterrupted) as stopped:
        trainer.train()
    assert stopped.value.signum == signal.SIGTERM and SaveThenSignal.saved == [4, 8]
    assert sorted(p.name for p in out.glob("checkpoint-*")) == ["checkpoint-4", "checkpoint-8"]
    assert [r["step"] for r in read_jsonl(out / "metrics.jsonl")] == list(range(1, 9))


def test_max_completions_stops_at_the_end_of_the_round_that_reaches_it(tiny_model_dir, sevens_jsonl, tmp_path):
    cfg = config(tiny_model_dir, sevens_jsonl, tmp_path / "run", max_steps=100, max_completions=17, save_steps=0)
    summary = GRPOTrainer(args=cfg, log=quiet).train()
    # 16 completions a round: the second round passes 17, and its 4 steps are all trained.
    assert (summary["steps"], summary["completions_sampled"]) == (8, 32)


# ------------------------------------------------------------------ sampled evaluation ----
def test_num_generations_eval_logs_sampled_groups_beside_greedy_and_leaves_training_alone(tiny_model_dir, sevens_jsonl, tmp_path):
    options = dict(steps_per_generation=1, num_iterations=1, max_steps=2, num_eval_prompts=4, eval_strategy="steps", eval_steps=2,
                   save_steps=0)
    plain = config(tiny_model_dir, sevens_jsonl, tmp_path / "plain", **options)
    GRPOTrainer(args=plain, log=quiet).train()
    trainer = GRPOTrainer(args=config(tiny_model_dir, sevens_jsonl, tmp_path / "sampled", num_generations_eval=3, **options), log=quiet)
    evaluated = []
    sample_groups = trainer.sampler.sample_groups

    def recorded(rows, step, seed=None, held_out=None):
        rollout, batch = sample_groups(rows, step, seed, held_out)
        if held_out is not None:
            evaluated.append((len(rows), held_out, batch["total"].tolist()))
        return rollout, batch

    trainer.sampler.sample_groups = recorded
    summary = trainer.train()
    # Before the first step and after the last: the 4 held-out prompts x 3 completions each, in one chunk.
    assert [(n, g, len(totals)) for n, g, totals in evaluated] == [(4, 3, 12), (4, 3, 12)]
    expected = sum(evaluated[1][2]) / 12
    rows, before = read_jsonl(tmp_path / "sampled" / "metrics.jsonl"), read_jsonl(tmp_path / "plain" / "metrics.jsonl")
    assert rows[1]["eval/sampled/reward"] == pytest.approx(expected)
    assert rows[1]["eval/sampled/rewards/test_sevens/mean"] == pytest.approx(expected)  # one reward function, weight 1
    for key in ("eval/sampled/reward_std", "eval/sampled/rewards/test_sevens/std", "eval/sampled/accuracy",
                "eval/sampled/frac_reward_zero_std", "eval/sampled/completions/mean_length", "eval/accuracy", "eval/reward_mean"):
        assert key in rows[1], key
    assert summary["initial_eval"]["sampled/reward"] == pytest.approx(sum(evaluated[0][2]) / 12)
    # The sampled evaluation draws under its own seeds and is not counted: the training is the run without it.
    assert [r["completions_sampled"] for r in rows] == [16, 32]
    for ra, rb in zip(before, rows):
        assert (ra["reward"], ra["loss"]) == (rb["reward"], rb["loss"])
    assert not any(k.startswith("eval/sampled/") for r in before for k in r)  # off by default
    assert json.loads((tmp_path / "sampled" / "summary.json").read_text())["config"]["num_generations_eval"] == 3


# ----------------------------------------------------------- against TRL 1.20's own buffer ----
def step_pattern(steps: list[tuple[int, frozenset]]) -> list[tuple[int, int]]:
    """Each optimizer step as (its round, the first step of that round that trained the same rows), after checking that a
    pass's steps share no row and together take the whole round."""
    pattern, first_of = [], {}
    for step, (rnd, rows) in enumerate(steps):
        same = [s for s, (r, seen) in enumerate(steps[:step]) if r == rnd and seen == rows]
        assert same or not any(r == rnd and seen & rows for r, seen in steps[:step]), step  # a part is taken whole or not at all
        pattern.append((rnd, first_of.setdefault((rnd, rows), same[0] if same else step)))
    return pattern


@pytest.mark.slow
@pytest.mark.parametrize(("steps_per_generation", "accumulation", "iterations"), [(2, 1, 1), (2, 1, 2), (4, 2, 2), (1, 1, 3), (3, 1, 2)])
def test_the_rounds_are_trls_buffer(steps_per_generation, accumulation, iterations):
    """TRL's _prepare_inputs, driven as Trainer drives it (accumulation micro-steps per optimizer step), samples at the same
    optimizer steps as ours and trains the same share of its round at each, each share num_iterations times."""
    from types import SimpleNamespace

    from trl import GRPOTrainer as TRLTrainer

    per_device, max_steps = 4, 3 * steps_per_generation // accumulation * iterations + 1  # three rounds and a step of a fourth
    batch_rows = per_device * steps_per_generation
    rounds_sampled = []

    def generate(_batch):
        rnd = len(rounds_sampled)
        rounds_sampled.append(rnd)
        ids = torch.arange(batch_rows) + 1000 * rnd
        return {"row": ids, "completion_ids": torch.ones(batch_rows, 2, dtype=torch.long), "completion_mask": torch.ones(batch_rows, 2)}

    trl = SimpleNamespace(model=SimpleNamespace(training=True), num_iterations=iterations, _buffered_inputs=None, _step=0,
                          state=SimpleNamespace(global_step=0), pad_to_multiple_of=None, _generate_and_score_completions=generate,
                          args=SimpleNamespace(steps_per_generation=steps_per_generation, gradient_accumulation_steps=accumulation,
                                               per_device_train_batch_size=per_device, ignore_data_skip=False))
    theirs = []
    for step in range(max_steps):
        rows = set()
        for _ in range(accumulation):
            inputs = TRLTrainer._prepare_inputs.__wrapped__(trl, {})
            rows |= set(inputs["row"].tolist())
            trl._step += 1  # as their training_step counts micro-steps
        trl.state.global_step = step + 1
        theirs.append((int(min(rows)) // 1000, frozenset(rows)))
    # Ours: the trainer's loop over Round, one shard per accumulation step of per_device rows.
    ours, rnd, count = [], None, 0
    parts = steps_per_generation // accumulation
    for _ in range(max_steps):
        if rnd is None or rnd.done:
            batch = {"advantages": torch.zeros(batch_rows), "local": slice(0, batch_rows),
                     "shards": [slice(i, i + per_device) for i in range(0, batch_rows, per_device)]}
            rnd, count = Round(rollout_of(batch_rows), batch, FixedLogprobs(), parts=parts, iterations=iterations), count + 1
        part = rnd.next()
        ours.append((count - 1, frozenset(part.rollout.texts)))
    assert step_pattern(theirs) == step_pattern(ours)
    assert len(rounds_sampled) == ours[-1][0] + 1 == 4
    assert all(len(rows) == per_device * accumulation for _, rows in theirs + ours)
