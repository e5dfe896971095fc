"""Our LM GRPO trainer against Hugging Face TRL's GRPOTrainer, side by side in one run, with the roofline and a profile.

    .venv/bin/pip install -e '.[bench]'
    .venv/bin/python scripts/bench_lm.py            # writes benchmarks/lm.json and benchmarks/lm.md

What is measured, and how:

* **The fight.** Both trainers fine-tune the same local copy of the built-in tiny model (the
  warm-started ``builtin:tiny``, 1.06M-parameter Llama, float32) on two-digit addition with the
  same 0/1 ``exact_match`` reward (``reward_fns``), the same prompts in the same order, the same G,
  prompts per step, max_completion_length, mu (num_iterations), beta, learning rate and schedule,
  and the same number of generation rounds, so both sample exactly steps * prompts * G
  completions. The runs alternate, ours then TRL, ``repeats`` times (repetition r uses seed
  ``seed + r`` on both sides). Every run is a fresh child process with the same torch threads and
  environment, so its peak resident memory is its own.
* **Throughput** of a run is completions (and generated tokens, EOS included) over its training
  time: the sum of its per-step wall times, each from the start of generating a batch to the end
  of the optimizer update(s) on it. Ours: the trainer's own ``step_time`` metric. TRL: a callback
  from ``on_step_begin`` to ``on_step_end``. Start-up, evaluation and saving are outside.
* **Peak memory** is the child's ``ru_maxrss`` at the end of its last training step (ours: the
  trainer's ``memory/peak_mb`` metric, which is that number; TRL: read in ``on_step_end``). The
  whole-process peak (evaluation included) comes from ``os.wait4`` and is reported beside it.
* **Held-out accuracy**: our ``grpo_lm.lm.evaluation.evaluate`` (greedy, exact match) on the first
  ``num_eval_prompts`` held-out prompts, run on each side's final in-memory model in its child.
* **Roofline** (one more child, same threads): the best float32 ``torch.mm`` throughput over a few
  square sizes; FLOPs per generated token = 2 * non-embedding params + 2 * d_model * vocab (the
  output head, a real matmul although its weights are tied to the embedding) + 4 * n_layers *
  context * d_model (QK^T and AV over the attended context); so the roofline in tokens/s. Against
  it: raw ``model.generate`` on one step's batch (B = prompts * G, same sampling settings), our
  ``sample`` on that same batch, and our rollout tokens/s inside training.
* **Profile**: where one of our training steps spends its time (generation, scoring, old/ref
  log-prob recompute, forward, backward, optimizer, other), from timers wrapped around the
  trainer's own calls over ``profile_steps`` steps, plus the top torch operators of two steps.

Writes ``lm.json`` and ``lm.md`` under ``out``; runs, child logs and the model copy go under
``work_dir``. Each child is this file run as ``bench_lm.py child SPEC.json``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any, Literal

from grpo_lm.outputs import peak_memory_mb  # standard library only: this parent process stays free of torch

ROOT = Path(__file__).resolve().parent.parent
TASK = "addition"
REWARD = "exact_match"


@dataclass
class BenchArgs:
    """Options of scripts/bench_lm.py (shared by both sides unless a field says otherwise)."""

    steps: int = 300
    """Generation rounds per run. Both sides: max_steps = steps * num_iterations optimizer steps, one round per num_iterations."""
    repeats: int = 3
    """Runs per side, alternating ours, TRL, ours, TRL, ..."""
    seed: int = 0
    """Repetition r uses seed + r on both sides."""
    prompts_per_step: int = 16
    """Distinct prompts per generation round (TRL: generation_batch_size / num_generations)."""
    num_generations: int = 8
    """G, completions per prompt."""
    max_completion_length: int = 8
    """Most tokens sampled per completion."""
    num_iterations: int = 1
    """mu, optimizer updates per generated batch."""
    beta: float = 0.0
    """KL weight to the frozen starting model (0 loads no reference on either side)."""
    learning_rate: float = 1e-4
    """AdamW peak learning rate (our preset's)."""
    warmup_steps: int = 10
    """Linear warm-up in optimizer updates, then constant (our preset's constant_with_warmup)."""
    loss_type: Literal["grpo", "dapo", "dr_grpo"] = "grpo"
    """Token-loss aggregation; these three mean the same on both sides (grpo = mean over sequences of each one's token mean)."""
    threads: int = 2
    """torch.set_num_threads in every child, both sides and the roofline alike."""
    num_eval_prompts: int = 500
    """Held-out prompts scored greedily after training (the first N of the held-out split)."""
    profile_steps: int = 20
    """Our training steps timed phase by phase (after 2 untimed warm-up steps)."""
    generate_repeats: int = 10
    """Timed repetitions of raw model.generate and of our sample() on one step's batch."""
    matmul_sizes: list[int] = field(default_factory=lambda: [256, 512, 1024, 2048])
    """Square float32 matmul sizes tried for the machine's FLOP/s; the best one counts."""
    work_dir: str = "runs/bench_lm"
    """Model copy, prompt streams, run outputs and one log per child."""
    out: str = "benchmarks"
    """Directory that gets lm.json and lm.md."""

    @property
    def batch_size(self) -> int:
        """Completions per generation round, prompts_per_step * num_generations."""
        return self.prompts_per_step * self.num_generations


# --------------------------------------------------------------------------------- helpers ----
def non_embedding_params(model: Any) -> int:
    """Parameters outside the token embedding (and outside an untied output head); tied weights count once."""
    emb = model.get_input_embeddings().weight
    head = model.get_output_embeddings().weight
    total = sum(p.numel() for p in model.parameters())  # parameters() yields a tied tensor once
    return total - emb.numel() - (0 if head is emb else head.numel())


def flops_per_token(n_non_embedding: int, d_model: int, n_layers: int, vocab: int, context: float) -> float:
    """Forward FLOPs for one token that attends to ``context`` positions.

    2 * N (one multiply-add per non-embedding weight; N also holds the norms' few weights, which
    cost less) + 2 * d_model * vocab (the output head) + 4 * n_layers * context * d_model (QK^T and
    the weighted sum of V, each 2 * context * d_model). Rotary embeddings, softmax and the
    activation are left out: they are O(d_model) per token, not O(d_model^2).
    """
    return 2 * n_non_embedding + 2 * d_model * vocab + 4 * n_layers * context * d_model


def matmul_gflops(n: int, m: int | None = None, k: int | None = None, min_seconds: float = 0.3) -> float:
    """Measured float32 ``torch.mm`` GFLOP/s for [n, k] @ [k, m] (square n by default)."""
    import torch

    m, k = m or n, k or n
    a, b, c = torch.randn(n, k), torch.randn(k, m), torch.empty(n, m)
    for _ in range(3):  # warm-up: thread pool start, page faults
        torch.mm(a, b, out=c)
    reps, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < min_seconds:
        torch.mm(a, b, out=c)
        reps += 1
    return 2 * n * m * k * reps / elapsed / 1e9


def spread(values: list[float]) -> dict[str, float]:
    """Median, min and max of a list of numbers."""
    return {"median": statistics.median(values), "min": min(values), "max": max(values)}


def child_env(threads: int) -> dict[str, str]:
    """The same environment for every child: thread counts pinned, no hub, no progress bars."""
    env = dict(os.environ)
    env.update({"OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads), "TOKENIZERS_PARALLELISM": "false",
                "HF_HUB_OFFLINE": "1", "TQDM_DISABLE": "1", "PYTHONHASHSEED": "0"})
    return env


def launch(spec: dict[str, Any], work: Path, name: str, threads: int, script: Path | None = None) -> dict[str, Any]:
    """Run ``script`` (default this file) as ``child SPEC`` in a fresh process; its result plus the whole child's peak RSS (os.wait4).

    On Linux a child's ru_maxrss starts from the parent's resident set at the fork, so this parent
    keeps to the standard library (no torch): every number a child reports is then its own.
    """
    (work / "specs").mkdir(parents=True, exist_ok=True)
    (work / "logs").mkdir(parents=True, exist_ok=True)
    spec_path, result_path = work / "specs" / f"{name}.json", work / "specs" / f"{name}.result.json"
    result_path.unlink(missing_ok=True)
    spec_path.write_text(json.dumps({**spec, "result": str(result_path)}, indent=2))
    with (work / "logs" / f"{name}.log").open("w") as log:
        proc = subprocess.Popen([sys.executable, str((script or Path(__file__)).resolve()), "child", str(spec_path)], cwd=ROOT,
                                stdout=log, stderr=subprocess.STDOUT, env=child_env(threads))
        # wait4 gives this one child's rusage; RUSAGE_CHILDREN would be the max over all children so far.
        _, status, usage = os.wait4(proc.pid, 0)
    if os.waitstatus_to_exitcode(status) != 0:
        raise RuntimeError(f"child {name} failed (exit {os.waitstatus_to_exitcode(status)}); see {work / 'logs' / (name + '.log')}")
    return {**json.loads(result_path.read_text()), "peak_rss_mb_process": usage.ru_maxrss / 1024}


def clock_sampling(owner: Any, name: str, batch_size: int, rows: Callable[[tuple, dict], int]) -> dict[str, float]:
    """Time spent in ``owner.name``, each side's rollout call, on training batches (``batch_size`` rows; evaluation batches are other sizes).

    Ours is grpo_lm's ``sample`` (model.generate plus the shared prompt prefill before it); TRL's is
    ``model.generate``, which is its whole rollout. So each run also says how its step time splits
    between sampling and the rest (scoring, forward, backward, optimizer, bookkeeping).
    """
    clock = {"seconds": 0.0, "calls": 0}
    call = getattr(owner, name)

    def timed(*a: Any, **k: Any) -> Any:
        start = time.perf_counter()
        out = call(*a, **k)
        if rows(a, k) == batch_size:
            clock["seconds"] += time.perf_counter() - start
            clock["calls"] += 1
        return out

    setattr(owner, name, timed)
    return clock


def eval_rows(n: int) -> list[dict[str, Any]]:
    """The first n held-out rows of the task, as our trainer evaluates them."""
    from grpo_lm.lm.tasks import builtin_task_data

    test = builtin_task_data(TASK)["test"]
    return test.select(range(min(n, len(test)))).to_list()


# ------------------------------------------------------------------------------ our side ----
def ours_config(args: BenchArgs, seed: int, model_path: str, run_dir: Path, max_steps: int | None = None) -> Any:
    """Our GRPOConfig for the fight. unbiased_std matches TRL's Bessel-corrected group std."""
    from grpo_lm.config import GRPOConfig

    return GRPOConfig(
        model_name_or_path=model_path, task=TASK, reward_funcs=[REWARD], dtype="float32", device="cpu", seed=seed,
        num_generations=args.num_generations, prompts_per_step=args.prompts_per_step, max_completion_length=args.max_completion_length,
        temperature=1.0, top_p=1.0, top_k=0, loss_type=args.loss_type, scale_rewards="group", unbiased_std=True,
        epsilon=0.2, beta=args.beta, num_iterations=args.num_iterations, learning_rate=args.learning_rate,
        lr_scheduler_type="constant_with_warmup", warmup_steps=args.warmup_steps, weight_decay=0.0, max_grad_norm=1.0,
        max_steps=max_steps or args.steps * args.num_iterations, output_dir=str(run_dir), overwrite=True,
        # The trainer's own evaluations run outside the timed steps; one prompt keeps them short, the
        # real held-out score is taken after training with the same function on both sides.
        num_eval_prompts=1, eval_strategy="no", save_steps=0, log_completions_steps=0,
    )


def run_ours(spec: dict[str, Any]) -> dict[str, Any]:
    import torch

    args = BenchArgs(**spec["args"])
    torch.set_num_threads(args.threads)
    from grpo_lm.lm.evaluation import evaluate
    from grpo_lm.lm.trainer import GRPOTrainer
    from grpo_lm.outputs import read_jsonl

    rss_imports = peak_memory_mb()
    run_dir = Path(spec["run_dir"])
    trainer = GRPOTrainer(args=ours_config(args, spec["seed"], spec["model_path"], run_dir))
    # Record the prompt stream the trainer draws (observing only): TRL is then fed exactly these rows, in this order.
    drawn: list[dict[str, Any]] = []
    draw = trainer.sampler.next_prompts

    def recording(n: int) -> list[dict[str, Any]]:
        rows = draw(n)
        drawn.extend(rows)
        return rows

    trainer.sampler.next_prompts = recording  # type: ignore[method-assign]
    import grpo_lm.lm.rollouts as rollouts_module

    generate = clock_sampling(rollouts_module, "sample", args.batch_size, lambda a, k: len(a[2]))  # sample(model, tokenizer, prompts, ...)
    start = time.perf_counter()
    summary = trainer.train()
    wall = time.perf_counter() - start
    rows = read_jsonl(run_dir / "metrics.jsonl")
    policy = trainer.accelerator.unwrap_model(trainer.model)
    accuracy = evaluate(policy, trainer.tokenizer, eval_rows(args.num_eval_prompts), max_completion_length=args.max_completion_length)
    Path(spec["prompts_file"]).write_text(json.dumps([{"prompt": r["prompt"], "answer": r["answer"]} for r in drawn]))
    return {
        "train_seconds": sum(r["step_time"] for r in rows),
        "train_call_seconds": wall,  # trainer.train() whole: also its two 1-prompt evaluations, the final save and the plot
        "completions": summary["completions_sampled"],
        "completion_tokens": round(sum(r["completions/mean_length"] * args.batch_size for r in rows if "completions/mean_length" in r)),
        "optimizer_updates": len(rows),
        "peak_rss_mb": rows[-1]["memory/peak_mb"],
        "rss_mb_after_imports": rss_imports,
        "heldout_accuracy": accuracy["accuracy"],
        "train_reward_last10": statistics.mean([r["reward"] for r in rows if "reward" in r][-10:]),
        "generate_seconds": generate["seconds"],
        "step_seconds": [r["step_time"] for r in rows],
        "full_config": {f.name: getattr(trainer.cfg, f.name) for f in dataclasses.fields(trainer.cfg)},  # every option, as resolved
    }


# ------------------------------------------------------------------------------ TRL side ----
def trl_config(args: BenchArgs, seed: int, run_dir: Path) -> Any:
    """TRL's GRPOConfig for the fight: every optimizer update sees one of our rounds (prompts * G completions)."""
    import torch
    from trl import GRPOConfig

    return GRPOConfig(
        output_dir=str(run_dir), seed=seed, use_cpu=True, use_vllm=False,
        # float32 like ours: TRL turns bf16 on by default, and gradient checkpointing too (ours is off).
        bf16=False, fp16=False, activation_checkpointing=False, model_init_kwargs={"dtype": torch.float32},
        # One generation round of prompts * G completions per optimizer update, nothing accumulated:
        # per_device_train_batch_size counts completions, steps_per_generation 1 makes generation_batch_size the same.
        per_device_train_batch_size=args.batch_size, gradient_accumulation_steps=1, steps_per_generation=1,
        num_generations=args.num_generations, max_completion_length=args.max_completion_length,
        max_steps=args.steps * args.num_iterations, num_iterations=args.num_iterations,
        temperature=1.0, top_p=1.0, top_k=0, generation_kwargs={"min_new_tokens": 1},  # ours never samples an empty completion
        loss_type=args.loss_type, scale_rewards="group", epsilon=0.2, beta=args.beta, importance_sampling_level="token",
        learning_rate=args.learning_rate, lr_scheduler_type="constant_with_warmup", warmup_steps=args.warmup_steps,
        weight_decay=0.0, max_grad_norm=1.0,
        # The prompts come already in our trainer's order: no reshuffle.
        shuffle_dataset=False,
        logging_steps=1, save_strategy="no", eval_strategy="no", report_to="none", disable_tqdm=True,
    )


def step_clock() -> Any:
    """A TRL callback that keeps the wall time of each optimizer step (generation included when the step generates), as
    ``seconds``, and the peak RSS after it, as ``rss``. Built in the child: transformers is imported here, not in the parent."""
    from transformers import TrainerCallback

    class StepClock(TrainerCallback):
        def __init__(self) -> None:
            self.seconds: list[float] = []
            self.rss = 0.0
            self._start = 0.0

        def on_step_begin(self, *_: Any, **__: Any) -> None:
            self._start = time.perf_counter()

        def on_step_end(self, *_: Any, **__: Any) -> None:
            self.seconds.append(time.perf_counter() - self._start)
            self.rss = peak_memory_mb()

    return StepClock()


def run_trl(spec: dict[str, Any]) -> dict[str, Any]:
    import torch

    args = BenchArgs(**spec["args"])
    torch.set_num_threads(args.threads)
    import trl
    from datasets import Dataset
    from transformers import AutoTokenizer

    from grpo_lm.lm.evaluation import evaluate
    from reward_fns import load_reward_func

    rss_imports = peak_memory_mb()
    _, reward = load_reward_func(REWARD)
    counts = {"completions": 0, "tokens": 0}

    def exact_match(prompts: list[Any], completions: list[str], completion_ids: list[list[int]], **kwargs: Any) -> list[float | None]:
        """Our reward under TRL's keyword contract; it also counts what TRL sampled (completion_ids end at EOS, as ours)."""
        counts["completions"] += len(completions)
        counts["tokens"] += sum(len(ids) for ids in completion_ids)
        return reward(prompts=prompts, completions=completions, completion_ids=completion_ids, **kwargs)

    clock = step_clock()
    tokenizer = AutoTokenizer.from_pretrained(spec["model_path"])
    rows = json.loads(Path(spec["prompts_file"]).read_text())
    trainer = trl.GRPOTrainer(model=spec["model_path"], reward_funcs=exact_match, args=trl_config(args, spec["seed"], Path(spec["run_dir"])),
                              train_dataset=Dataset.from_list(rows), processing_class=tokenizer, callbacks=[clock])
    generate = clock_sampling(trainer.model, "generate", args.batch_size, lambda a, k: k["input_ids"].shape[0])
    start = time.perf_counter()
    trainer.train()
    wall = time.perf_counter() - start
    rewards = [r["reward"] for r in trainer.state.log_history if "reward" in r]
    accuracy = evaluate(trainer.model, tokenizer, eval_rows(args.num_eval_prompts), max_completion_length=args.max_completion_length)
    return {
        "train_seconds": sum(clock.seconds),
        "train_call_seconds": wall,  # trainer.train() whole: also its set-up and logging
        "completions": counts["completions"],
        "completion_tokens": counts["tokens"],
        "optimizer_updates": len(clock.seconds),
        "peak_rss_mb": clock.rss,
        "rss_mb_after_imports": rss_imports,
        "heldout_accuracy": accuracy["accuracy"],
        "train_reward_last10": statistics.mean(rewards[-10:]),
        "generate_seconds": generate["seconds"],
        "step_seconds": clock.seconds,
        "trl_version": trl.__version__,
        "activation_checkpointing": bool(getattr(trainer.model, "is_activation_checkpointing", False)),  # must be False, as ours
        "full_config": json.loads(trainer.args.to_json_string()),  # every GRPOConfig / TrainingArguments field as TRL resolved it
    }


# ---------------------------------------------------------------------- roofline, profile ----
class PhaseTimer:
    """Seconds per phase, accumulated by wrappers put around the trainer's own calls."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)

    def wrap(self, fn: Callable[..., Any], phase: str | Callable[[], str]) -> Callable[..., Any]:
        def timed(*a: Any, **k: Any) -> Any:
            name = phase() if callable(phase) else phase  # decided at call time (e.g. grad on or off)
            start = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                self.seconds[name] += time.perf_counter() - start

        return timed


def time_generation(model: Any, fn: Callable[[], int], repeats: int) -> dict[str, float]:
    """Run ``fn`` (which generates and returns its completion-token count) ``repeats`` times after a warm-up:
    tokens/s over all of them, median seconds, and the share of the time spent inside model.forward."""
    clock = {"inside": 0.0, "entered": 0.0}

    def enter(*_: Any) -> None:
        clock["entered"] = time.perf_counter()

    def leave(*_: Any) -> None:
        clock["inside"] += time.perf_counter() - clock["entered"]

    fn()  # warm-up
    hooks = [model.register_forward_pre_hook(enter), model.register_forward_hook(leave)]
    times, tokens = [], 0
    try:
        for _ in range(repeats):
            start = time.perf_counter()
            tokens += fn()
            times.append(time.perf_counter() - start)
    finally:
        for h in hooks:
            h.remove()
    # Sampled lengths vary from call to call, so tokens and seconds are summed over all the calls.
    return {"median_seconds": statistics.median(times), "completion_tokens_per_call": tokens / repeats,
            "tokens_per_s": tokens / sum(times), "fraction_in_model_forward": clock["inside"] / sum(times)}


def train_round(trainer: Any, rollout: Any, batch: dict[str, Any]) -> dict[str, float]:
    """Every optimizer step of one generation round, as the trainer's loop takes them; the last step's loss statistics."""
    from grpo_lm.lm.rounds import Round

    rnd = Round(rollout, batch, trainer.updater, parts=trainer.cfg.parts_per_round, iterations=trainer.cfg.num_iterations)
    while not rnd.done:
        part = rnd.next()
        losses = trainer.optimize(part.rollout, part.advantages, part.shards, old=part.old, ref=part.ref)
    return losses


def run_profile(spec: dict[str, Any]) -> dict[str, Any]:
    import warnings

    import torch

    args = BenchArgs(**spec["args"])
    torch.set_num_threads(args.threads)
    import torch.nn.functional as F
    from torch.profiler import ProfilerActivity, profile

    import grpo_lm.lm.rollouts as rollouts_module
    import grpo_lm.lm.trainer as trainer_module
    import grpo_lm.lm.update as update_module
    from grpo_lm.lm.evaluation import evaluate
    from grpo_lm.lm.generation import completion_mask, sample

    # 1. The machine: best float32 matmul, and one shaped like a decode step's MLP matmul.
    by_size = {n: max(matmul_gflops(n) for _ in range(3)) for n in args.matmul_sizes}  # best of 3: the machine is shared
    config = ours_config(args, args.seed, spec["model_path"], Path(spec["run_dir"]), max_steps=(args.profile_steps + 2) * args.num_iterations)
    trainer = trainer_module.GRPOTrainer(args=config)
    model, tokenizer = trainer.accelerator.unwrap_model(trainer.model), trainer.tokenizer
    cfg = model.config
    decode_shaped = max(matmul_gflops(args.batch_size, cfg.intermediate_size, cfg.hidden_size) for _ in range(3))
    initial_accuracy = evaluate(model, tokenizer, eval_rows(args.num_eval_prompts), max_completion_length=args.max_completion_length)["accuracy"]

    # 2. Our step, phase by phase: timers around the trainer's calls (the trainer itself is unchanged).
    timer = PhaseTimer()
    rollouts_module.sample = timer.wrap(rollouts_module.sample, "generation")
    update_module.policy_loss = timer.wrap(update_module.policy_loss, "forward")
    trainer.updater.logprobs = timer.wrap(trainer.updater.logprobs, lambda: "forward" if torch.is_grad_enabled() else "logprob_recompute")
    trainer.accelerator.backward = timer.wrap(trainer.accelerator.backward, "backward")
    trainer.accelerator.clip_grad_norm_ = timer.wrap(trainer.accelerator.clip_grad_norm_, "optimizer")
    trainer.updater.optimizer.step = timer.wrap(trainer.updater.optimizer.step, "optimizer")
    # torch's scheduler notices the wrapped step and warns that it may be called out of order; it is not.
    warnings.filterwarnings("ignore", message="Seems like `optimizer.step\\(\\)` has been overridden")
    totals: dict[str, float] = defaultdict(float)
    generated = prompt_tokens = prompt_width = completion_width = 0
    for i in range(args.profile_steps + 2):
        if i == 2:  # the first steps pay one-off costs (lazy init, allocator growth): not timed
            timer.seconds.clear()
            totals.clear()
            generated = prompt_tokens = prompt_width = completion_width = 0
        t0 = time.perf_counter()
        rollout, batch = trainer.generate_and_score()
        t1 = time.perf_counter()
        losses = train_round(trainer, rollout, batch)
        t2 = time.perf_counter()
        trainer.step += 1
        trainer.run_log.step_metrics(batch, losses, step=trainer.step, completions_sampled=trainer.sampler.completions_sampled,
                                     num_tokens=trainer.num_tokens, epoch=trainer.sampler.prompts_consumed / len(trainer.data["train"]),
                                     step_time=t2 - t0, peak_mb=peak_memory_mb(trainer.accelerator.device))
        t3 = time.perf_counter()
        totals["generate_and_score"] += t1 - t0
        totals["optimize"] += t2 - t1
        totals["step_metrics"] += t3 - t2
        totals["step"] += t3 - t0
        generated += int(rollout.completion_mask.sum())
        prompt_tokens += int(rollout.prompt_mask.sum())
        # Padded widths: the positions the forward/backward actually computes.
        prompt_width += rollout.prompt_ids.shape[1]
        completion_width += rollout.completion_ids.shape[1]
    for name in ("generation", "forward", "backward", "optimizer"):
        if timer.seconds[name] == 0:
            raise RuntimeError(f"profile: no time was recorded for '{name}'; the trainer's calls changed, update run_profile")
    s = defaultdict(float, timer.seconds)  # a copy: the profiler steps below go through the same timers
    phases = {
        "generation": s["generation"],
        "scoring": totals["generate_and_score"] - s["generation"],  # rewards, correctness, advantages
        "logprob_recompute": s["logprob_recompute"],  # old (mu > 1) and reference (beta > 0) log-probs
        "forward": s["forward"],  # policy log-probs with grad, entropy, loss
        "backward": s["backward"],
        "optimizer": s["optimizer"],  # grad-norm clip and AdamW step
        "other": totals["optimize"] - s["logprob_recompute"] - s["forward"] - s["backward"] - s["optimizer"] + totals["step_metrics"],
    }
    n = args.profile_steps
    profile_table = {k: {"seconds_per_step": v / n, "percent": 100 * v / totals["step"]} for k, v in phases.items()}

    # 3. The top torch operators of two more steps (profiler on: slower, so only for the ranking).
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(2):
            rollout, batch = trainer.generate_and_score()
            train_round(trainer, rollout, batch)
    ops = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)[:12]
    top_ops = [{"op": e.key, "self_cpu_ms_per_step": e.self_cpu_time_total / 1e3 / 2, "calls_per_step": e.count / 2} for e in ops]

    # 4. Generation on one step's batch: raw model.generate and our sample() as the trainer calls it (prefill shared per group).
    rows = trainer.sampler.next_prompts(args.prompts_per_step)
    prompts = [r["prompt"] for r in rows for _ in range(args.num_generations)]
    tokenizer.padding_side = "left"
    enc = tokenizer(prompts, return_tensors="pt", padding=True, add_special_tokens=False)
    model.eval()
    sampling = {"do_sample": True, "temperature": 1.0, "top_p": 1.0, "top_k": 0, "min_new_tokens": 1, "use_cache": True,
                "max_new_tokens": args.max_completion_length, "pad_token_id": tokenizer.pad_token_id, "eos_token_id": tokenizer.eos_token_id}

    def raw_generate() -> int:
        with torch.no_grad():
            out = model.generate(**enc, **sampling)
        new = F.pad(out[:, enc["input_ids"].shape[1]:], (0, args.max_completion_length + enc["input_ids"].shape[1] - out.shape[1]),
                    value=tokenizer.pad_token_id)
        return int(completion_mask(new, tokenizer.eos_token_id)[0].sum())  # tokens up to and including EOS, as in training

    raw = time_generation(model, raw_generate, args.generate_repeats)
    ours_sample = time_generation(
        model, lambda: int(sample(model, tokenizer, prompts, max_completion_length=args.max_completion_length,
                                  group_size=trainer.sampler.prompt_group_size, fast=trainer.sampler.fast).completion_mask.sum()),
        args.generate_repeats)

    # 5. The roofline: FLOPs per generated token at the mean attended context of the rollouts.
    n_params = non_embedding_params(model)
    mean_prompt, mean_completion = prompt_tokens / (n * args.batch_size), generated / (n * args.batch_size)
    context = mean_prompt + (mean_completion + 1) / 2  # the k-th generated token attends to prompt + k positions
    per_token = flops_per_token(n_params, cfg.hidden_size, cfg.num_hidden_layers, cfg.vocab_size, context)
    best = max(by_size.values())
    rollout_tps = generated / s["generation"]
    # A training step's useful FLOPs: generation (prefill + decode), then one forward per log-prob
    # recompute and forward + backward (~3 forwards) per update, over prompt + completion tokens.
    train_tokens = mean_prompt + mean_completion
    passes = 1 + args.num_iterations * 3 + (args.num_iterations > 1) + (args.beta > 0)
    step_flops = per_token * args.batch_size * train_tokens * passes
    return {
        "initial_heldout_accuracy": initial_accuracy,
        "profile": {"steps": n, "batch_size": args.batch_size, "step_seconds": totals["step"] / n, "phases": profile_table,
                    "top_ops": top_ops, "mean_prompt_tokens": mean_prompt, "mean_completion_tokens": mean_completion,
                    "mean_prompt_width": prompt_width / n, "mean_completion_width": completion_width / n},
        "roofline": {
            "matmul_gflops_by_size": {str(k): v for k, v in by_size.items()},
            "matmul_gflops_best": best,
            "matmul_gflops_decode_shaped": decode_shaped,
            "decode_shaped_matmul": f"[{args.batch_size}, {cfg.hidden_size}] @ [{cfg.hidden_size}, {cfg.intermediate_size}]",
            "flops_per_token_formula": "2 * N_non_embedding + 2 * d_model * vocab + 4 * n_layers * context * d_model",
            "non_embedding_params": n_params,
            "d_model": cfg.hidden_size, "n_layers": cfg.num_hidden_layers, "vocab": cfg.vocab_size,
            "mean_context": context,
            "flops_per_generated_token": per_token,
            "roofline_tokens_per_s": best * 1e9 / per_token,
            "raw_generate": raw,
            "ours_sample_same_batch": ours_sample,
            "ours_rollout_tokens_per_s": rollout_tps,
            "ours_rollout_fraction_of_roofline": rollout_tps / (best * 1e9 / per_token),
            "ours_rollout_fraction_of_raw_generate": rollout_tps / raw["tokens_per_s"],
            "train_step_flops": step_flops,
            "train_step_passes": passes,
            "train_roofline_completions_per_s": args.batch_size * best * 1e9 / step_flops,
        },
    }


def child(spec_path: Path) -> int:
    spec = json.loads(spec_path.read_text())
    result = {"prepare": run_prepare, "ours": run_ours, "trl": run_trl, "profile": run_profile}[spec["side"]](spec)
    Path(spec["result"]).write_text(json.dumps(result, indent=2))
    return 0


# ------------------------------------------------------------------------------- results ----
def round_seconds(run: dict[str, Any], num_iterations: int) -> list[float]:
    """Wall time of each generation round: both sides log one step per optimizer update (mu per round)."""
    steps = run["step_seconds"]
    return [sum(steps[i:i + num_iterations]) for i in range(0, len(steps), num_iterations)]


def summarise(runs: list[dict[str, Any]], args: BenchArgs) -> dict[str, Any]:
    """One side's medians (with min and max) over its repetitions."""
    cps = [r["completions"] / r["train_seconds"] for r in runs]
    tps = [r["completion_tokens"] / r["train_seconds"] for r in runs]
    # A second, noise-robust view: completions per second of the median round, which a few slow
    # rounds (another process waking up on a shared machine) do not move.
    cps_round = [args.batch_size / statistics.median(round_seconds(r, args.num_iterations)) for r in runs]
    return {
        "completions_per_s": statistics.median(cps), "completions_per_s_spread": spread(cps),
        "completions_per_s_median_round": statistics.median(cps_round), "completions_per_s_median_round_spread": spread(cps_round),
        "tokens_per_s": statistics.median(tps), "tokens_per_s_spread": spread(tps),
        "peak_rss_mb": statistics.median(r["peak_rss_mb"] for r in runs), "peak_rss_mb_spread": spread([r["peak_rss_mb"] for r in runs]),
        "peak_rss_mb_process": statistics.median(r["peak_rss_mb_process"] for r in runs),
        "rss_mb_after_imports": statistics.median(r["rss_mb_after_imports"] for r in runs),
        "heldout_accuracy": statistics.median(r["heldout_accuracy"] for r in runs),
        "heldout_accuracy_spread": spread([r["heldout_accuracy"] for r in runs]),
        "train_seconds": statistics.median(r["train_seconds"] for r in runs),
        "generate_share": statistics.median(r["generate_seconds"] / r["train_seconds"] for r in runs),
        "completions": runs[0]["completions"],
        "runs": [{k: v for k, v in r.items() if k not in ("step_seconds", "full_config")} for r in runs],
    }


def settings(args: BenchArgs) -> dict[str, Any]:
    """Every setting of the fight, as each side receives it."""
    shared = {"model": "builtin:tiny (warm-started, copied to work_dir/model)", "task": TASK, "reward": REWARD, "dtype": "float32",
              "device": "cpu", "torch_threads": args.threads, "num_generations": args.num_generations,
              "prompts_per_step": args.prompts_per_step, "completions_per_round": args.batch_size,
              "max_completion_length": args.max_completion_length, "generation_rounds": args.steps, "num_iterations": args.num_iterations,
              "beta": args.beta, "learning_rate": args.learning_rate, "lr_scheduler": f"constant_with_warmup, {args.warmup_steps} warm-up updates",
              "optimizer": "AdamW (betas 0.9/0.999, eps 1e-8, weight_decay 0)", "max_grad_norm": 1.0, "loss_type": args.loss_type,
              "scale_rewards": "group", "group_std": "unbiased (Bessel)", "advantage_eps": 1e-4, "epsilon": 0.2, "epsilon_high": None,
              "importance_sampling_level": "token", "temperature": 1.0, "top_p": 1.0, "top_k": "off (0)", "min_new_tokens": 1,
              "num_eval_prompts": args.num_eval_prompts, "eval": "grpo_lm.lm.evaluation.evaluate, greedy, exact match",
              "seeds": [args.seed + r for r in range(args.repeats)]}
    return {
        "shared": shared,
        "ours": {"max_steps": args.steps * args.num_iterations, "micro_batch_size": "0 (whole round)", "unbiased_std": True,
                 "gradient_checkpointing": False,
                 "logprob_chunk_size": "null (automatic: unchunked at this vocabulary)"},
        "trl": {"max_steps": args.steps * args.num_iterations, "per_device_train_batch_size": args.batch_size,
                "gradient_accumulation_steps": 1, "steps_per_generation": 1, "generation_batch_size": args.batch_size,
                "use_cpu": True, "use_vllm": False, "bf16": False, "activation_checkpointing": False, "shuffle_dataset": False,
                "generation_kwargs": {"min_new_tokens": 1}, "optim": "adamw_torch_fused (TRL's default)", "logging_steps": 1},
    }


DIFFERENCES = [
    "Optimizer: the same kernel on both sides, torch's fused AdamW (TRL: transformers' default optim, adamw_torch_fused; "
    "ours: torch.optim.AdamW(fused=True) off the sharded engines).",
    "Model code: TRL runs transformers' LlamaForCausalLM (model.generate, then model(...) for the log-probs); ours runs the same "
    "parameters through fast_decoder (our default for a plain Llama): its own forward and decode loop with fused q/k/v and gate/up "
    "matmuls, a complex-multiply rotary embedding, a preallocated KV cache, and padding and finished rows left out of the per-token "
    "operators. Seeded alike the two draw the same tokens, and one batch gives the same loss and gradients (slow tests check both "
    "against TRL's own calls); the difference is work, not maths.",
    "Prompts in generation and scoring: ours runs each group's prompt once and repeats its keys and values for the G completions "
    "(share_prompt_forward, our default), and tokenizes it once; TRL runs all prompts * G rows.",
    "Step timing source: ours is the trainer's own step_time (it also covers the step's metrics row); TRL's is on_step_begin -> on_step_end, "
    "which covers generation, scoring, forward, backward, clipping, optimizer and scheduler but not the log call after it.",
    "Prompt order: ours draws its seeded per-epoch shuffle; TRL gets exactly those rows in that order with shuffle_dataset=False, "
    "so both see the same prompts at the same step.",
    "Group std: ours is set to unbiased_std=True (our default is the population std) to match TRL's Bessel-corrected std.",
    "Logging: ours writes a metrics.jsonl row per step; TRL logs every step to its log history (logging_steps=1). No completion tables "
    "on either side; progress bars off on both (TQDM_DISABLE, disable_tqdm).",
    "Log-prob forward: TRL asks transformers for a fused LM head (fused_lm_head=True, log-probs and entropy without the full logits); "
    "ours gathers from a [B, T, V] float32 log-softmax (V = 98 here, so small).",
    "Random streams differ: the same seed does not give the same samples across the two libraries.",
]


def fmt_spread(s: dict[str, float], digits: int = 0) -> str:
    return f"{s['median']:,.{digits}f} [{s['min']:,.{digits}f}-{s['max']:,.{digits}f}]"


def differences(results: dict[str, Any]) -> list[str]:
    """DIFFERENCES, plus the one this run measures: how wide our scored batch is next to TRL's (padded to its longest completion)."""
    prof, t = results["profile"], results["settings"]["shared"]["max_completion_length"]
    completion_width = prof["mean_completion_width"]
    if completion_width >= t - 1e-9:
        padding = f"ours pads every completion to max_completion_length ({t}) before scoring it, TRL only to the batch's longest"
    else:
        padding = f"both sides pad the completions only to the batch's longest before scoring them (ours: mean width {completion_width:.1f} of {t})"
    return [*DIFFERENCES, f"Scored width: {padding}. Padding is masked out of the loss, so it changes the work, not the update."]


def why(results: dict[str, Any]) -> str:
    """Where the throughput goes, in numbers taken from this run."""
    roof, prof, ours, trl = results["roofline"], results["profile"], results["ours"], results["trl"]
    phases = prof["phases"]
    effective = roof["ours_rollout_tokens_per_s"] * roof["flops_per_generated_token"] / 1e9
    fwd_bwd = phases["forward"]["percent"] + phases["backward"]["percent"]
    width = prof["mean_prompt_width"] + prof["mean_completion_width"]
    s = results["settings"]["shared"]
    recompute_ms = phases["logprob_recompute"]["seconds_per_step"] * 1e3
    recompute = ("On-policy (mu = 1, beta = 0) neither side recomputes old or reference log-probs (logprob_recompute 0 ms)."
                 if s["num_iterations"] == 1 and s["beta"] == 0 else
                 f"With mu = {s['num_iterations']} and beta = {s['beta']}, the old/reference log-probs cost {recompute_ms:.1f} ms per step.")
    return (
        f"Both trainers run the same eager PyTorch model, one operator at a time: TRL through transformers' modules "
        f"(model.generate, then a forward and a backward over prompt + completion), ours through fast_decoder, which computes the same "
        f"function with fewer operators, prompts shared per group and padding left out. Sampling is "
        f"{100 * ours['generate_share']:.0f}% of our training time and {100 * trl['generate_share']:.0f}% of TRL's. "
        f"Our rollout runs at {100 * roof['ours_rollout_fraction_of_raw_generate']:.0f}% of raw model.generate's speed on the same "
        f"batch, where {100 * roof['raw_generate']['fraction_in_model_forward']:.0f}% of generate is model.forward; yet it computes at "
        f"only {effective:.1f} GFLOP/s against {roof['matmul_gflops_best']:.0f} for a "
        f"matmul: at d_model {roof['d_model']} every operator of a decode step is too small to keep the matmul units busy, so "
        f"per-operator overhead, not FLOPs, sets the pace. Forward + backward are {fwd_bwd:.0f}% of our step. A sequence is "
        f"{width:.1f} padded positions (prompt + completion) for {prof['mean_prompt_tokens'] + prof['mean_completion_tokens']:.1f} "
        f"real tokens; TRL computes every position of every row, ours each group's prompt once and, under fast_decoder, only the real "
        f"tokens. " + recompute
    )


def markdown(results: dict[str, Any]) -> str:
    ours, trl, roof, prof = results["ours"], results["trl"], results["roofline"], results["profile"]
    s = results["settings"]["shared"]
    lines = [
        f"# LM benchmark: grpo-lm vs TRL {results['trl_version']} GRPOTrainer",
        "",
        f"{results['date']}, {results['machine']['cpu']} ({results['machine']['cores']} cores), torch {results['machine']['torch']}, "
        f"{s['torch_threads']} threads, float32. Built-in tiny model on {TASK}, {s['prompts_per_step']} prompts x G={s['num_generations']} "
        f"per round, {s['generation_rounds']} rounds ({ours['completions']:,} completions per run), mu={s['num_iterations']}, "
        f"beta={s['beta']}, lr {s['learning_rate']}, loss_type {s['loss_type']}; {len(ours['runs'])} runs per side, alternating. "
        f"Regenerate: `{results['command']}` ({results['wall_seconds'] / 60:.1f} min). Code: commit {results['code']['commit'][:10]}"
        + (f", with uncommitted changes to {', '.join(x.split()[-1] for x in results['code']['uncommitted_in_grpo_lm'])}"
           if results["code"]["uncommitted_in_grpo_lm"] else "") + ".",
        "",
        "| side | completions/s, median [min-max] | completions/s of the median round | tokens/s, median [min-max] | "
        "peak RSS MB (end of training) | peak RSS MB (whole child) | held-out accuracy, median [min-max] |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, r in (("ours (grpo_lm)", ours), (f"TRL {results['trl_version']}", trl)):
        lines.append(f"| {name} | {fmt_spread(r['completions_per_s_spread'])} | {fmt_spread(r['completions_per_s_median_round_spread'])} | "
                     f"{fmt_spread(r['tokens_per_s_spread'])} | "
                     f"{fmt_spread(r['peak_rss_mb_spread'])} | {r['peak_rss_mb_process']:,.0f} | {fmt_spread(r['heldout_accuracy_spread'], 3)} |")
    lines.append(f"| ours / TRL | {results['ratio_completions_per_s']:.2f}x | {results['ratio_completions_per_s_median_round']:.2f}x | "
                 f"{results['ratio_tokens_per_s']:.2f}x | "
                 f"{results['ratio_peak_rss_mb']:.2f}x | {ours['peak_rss_mb_process'] / trl['peak_rss_mb_process']:.2f}x | "
                 f"{results['heldout_accuracy_diff']:+.3f} |")
    lines += ["", "completions/s = completions over the sum of the rounds' wall times; \"of the median round\" = completions per round over "
              "the median round's time, which the occasional slow round on this shared machine does not move.",
              "", f"Held-out accuracy of the starting model: {results['initial_heldout_accuracy']:.3f} "
              f"({s['num_eval_prompts']} prompts, greedy). Resident set once each child has imported its libraries, before "
              f"the model loads: ours {ours['rss_mb_after_imports']:,.0f} MB, TRL {trl['rss_mb_after_imports']:,.0f} MB. "
              "Share of training time in sampling (ours: sample(), prefill included; TRL: model.generate): "
              f"ours {100 * ours['generate_share']:.0f}%, TRL {100 * trl['generate_share']:.0f}%.", "", "## Targets", ""]
    lines += [f"- {t['target']}: **{'met' if t['met'] else 'not met'}** ({t['measured']})" for t in results["targets"]]
    lines += ["", "## Why", "", why(results), "", "## Roofline", "",
              "| quantity | value |", "|---|---|",
              f"| matmul float32, best of {', '.join(roof['matmul_gflops_by_size'])} | {roof['matmul_gflops_best']:,.1f} GFLOP/s |",
              f"| matmul shaped like a decode MLP step, {roof['decode_shaped_matmul']} | {roof['matmul_gflops_decode_shaped']:,.1f} GFLOP/s |",
              f"| FLOPs per generated token: {roof['flops_per_token_formula']} (N = {roof['non_embedding_params']:,}, d = {roof['d_model']}, "
              f"V = {roof['vocab']}, context = {roof['mean_context']:.1f}) | {roof['flops_per_generated_token'] / 1e6:.3f} MFLOP |",
              f"| roofline (best matmul / FLOPs per token) | {roof['roofline_tokens_per_s']:,.0f} tokens/s |",
              f"| raw model.generate, one round's batch (B = {s['completions_per_round']}) | {roof['raw_generate']['tokens_per_s']:,.0f} tokens/s "
              f"({100 * roof['raw_generate']['fraction_in_model_forward']:.0f}% of it inside model.forward) |",
              f"| our sample() on the same batch | {roof['ours_sample_same_batch']['tokens_per_s']:,.0f} tokens/s |",
              f"| our rollout inside training | {roof['ours_rollout_tokens_per_s']:,.0f} tokens/s = "
              f"{100 * roof['ours_rollout_fraction_of_roofline']:.1f}% of the roofline, "
              f"{100 * roof['ours_rollout_fraction_of_raw_generate']:.0f}% of raw generate |",
              f"| whole training step at the roofline ({roof['train_step_passes']} passes over prompt + completion) | "
              f"{roof['train_roofline_completions_per_s']:,.0f} completions/s "
              f"(ours {ours['completions_per_s']:,.0f}, TRL {trl['completions_per_s']:,.0f}) |",
              "", f"## Profile of our training step ({prof['steps']} steps, {prof['step_seconds'] * 1e3:.1f} ms per step)", "",
              "| phase | ms per step | % |", "|---|---|---|"]
    lines += [f"| {k} | {v['seconds_per_step'] * 1e3:.1f} | {v['percent']:.1f} |" for k, v in prof["phases"].items()]
    lines += ["", "Top torch operators (self CPU time, profiler on, per step):", "", "| op | ms per step | calls per step |", "|---|---|---|"]
    lines += [f"| `{o['op']}` | {o['self_cpu_ms_per_step']:.1f} | {o['calls_per_step']:.0f} |" for o in prof["top_ops"]]
    lines += ["", "## Settings", "", "| setting | both sides |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in s.items()]
    for side in ("ours", "trl"):
        lines += ["", f"{'Ours' if side == 'ours' else 'TRL'} only: " + ", ".join(f"`{k}={v}`" for k, v in results["settings"][side].items()) + "."]
    lines += ["", "Every other option is at its default on each side; lm.json has both full configs as resolved "
              "(settings.ours_full_config, settings.trl_full_config)."]
    lines += ["", "## What differs, and why", ""] + [f"- {d}" for d in results["differences"]]
    lines += ["", "## Runs", "", "| run | side | seed | train s | of it sampling | completions/s | tokens/s | peak RSS MB | "
              "held-out acc | train reward (last 10) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in results["runs"]:
        share = 100 * r["generate_seconds"] / r["train_seconds"]
        lines.append(f"| {r['rep']} | {r['side']} | {r['seed']} | {r['train_seconds']:.1f} | {share:.0f}% | "
                     f"{r['completions'] / r['train_seconds']:,.0f} | "
                     f"{r['completion_tokens'] / r['train_seconds']:,.0f} | {r['peak_rss_mb']:,.0f} | {r['heldout_accuracy']:.3f} | "
                     f"{r['train_reward_last10']:.3f} |")
    return "\n".join(lines) + "\n"


def machine() -> dict[str, Any]:
    """What ran the benchmark (library versions from their metadata: the parent imports no torch, see launch)."""
    from importlib.metadata import version

    cpu = platform.processor() or platform.machine()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        cpu = next((line.split(":", 1)[1].strip() for line in cpuinfo.read_text().splitlines() if line.startswith("model name")), cpu)
    return {"cpu": cpu, "cores": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
            **{name: version(name) for name in ("torch", "transformers", "accelerate", "trl", "datasets")}}


def code_state() -> dict[str, Any]:
    """The commit measured, and any uncommitted change to the trainer's packages (the numbers are theirs too)."""
    def git(*cmd: str) -> str:
        done = subprocess.run(["git", *cmd], cwd=ROOT, capture_output=True, text=True)
        return done.stdout.rstrip() if done.returncode == 0 else ""  # rstrip: porcelain lines start with a status column

    return {"commit": git("rev-parse", "HEAD"), "uncommitted_in_grpo_lm": git("status", "--porcelain", "grpo_lm", "reward_fns").splitlines()}


def run_prepare(spec: dict[str, Any]) -> dict[str, Any]:
    """The warm-started builtin:tiny (built once and cached, as `grpo-lm train` does), copied to work_dir/model for both sides."""
    from grpo_lm.config import GRPOConfig
    from grpo_lm.lm.models import resolve_model_path
    from grpo_lm.lm.tasks import builtin_task_data

    args, defaults = BenchArgs(**spec["args"]), GRPOConfig()
    cached = resolve_model_path("builtin:tiny", train=builtin_task_data(TASK)["train"], data_key=f"task:{TASK}",
                                warmstart_target_accuracy=defaults.warmstart_target_accuracy, warmstart_max_steps=defaults.warmstart_max_steps,
                                max_completion_length=args.max_completion_length)
    target = Path(args.work_dir).resolve() / "model"
    shutil.rmtree(target, ignore_errors=True)
    shutil.copytree(cached, target)
    return {"model_path": str(target), "built_from": str(cached)}


def main(argv: list[str]) -> int:
    if argv[:1] == ["child"]:
        return child(Path(argv[1]))
    from grpo_lm.argparsing import parse_args
    from grpo_lm.errors import ConfigError

    try:
        args = parse_args(BenchArgs, argv, "bench_lm.py", __doc__.split("\n\n")[0])
    except ConfigError as exc:
        print(f"bench_lm.py: error: {exc}", file=sys.stderr)
        return 2
    start = time.perf_counter()
    work, out = Path(args.work_dir), Path(args.out)
    work.mkdir(parents=True, exist_ok=True)
    prepared = launch({"args": asdict(args), "side": "prepare"}, work, "prepare", args.threads)
    base = {"args": asdict(args), "model_path": prepared["model_path"]}
    runs: list[dict[str, Any]] = []
    for rep in range(args.repeats):
        seed = args.seed + rep
        prompts_file = str((work / f"prompts-seed{seed}.json").resolve())
        for side in ("ours", "trl"):  # ours first: it draws the prompt stream TRL then replays
            spec = {**base, "side": side, "seed": seed, "prompts_file": prompts_file, "run_dir": str((work / f"{side}-rep{rep}").resolve())}
            r = {"rep": rep, "side": side, "seed": seed, **launch(spec, work, f"rep{rep}-{side}", args.threads)}
            runs.append(r)
            print(f"rep {rep} {side:4s} seed {seed}: {r['completions'] / r['train_seconds']:,.0f} completions/s, "
                  f"{r['completion_tokens'] / r['train_seconds']:,.0f} tokens/s, peak RSS {r['peak_rss_mb']:,.0f} MB, "
                  f"held-out acc {r['heldout_accuracy']:.3f} ({r['train_seconds']:.1f} s of training)", flush=True)
    for r in runs:
        if r["completions"] != args.steps * args.batch_size:
            raise RuntimeError(f"{r['side']} rep {r['rep']} sampled {r['completions']} completions, expected {args.steps * args.batch_size}")
    prof = launch({**base, "side": "profile", "run_dir": str((work / "profile").resolve())}, work, "profile", args.threads)
    roof = prof["roofline"]
    print(f"roofline: matmul {roof['matmul_gflops_best']:,.1f} GFLOP/s, {roof['flops_per_generated_token'] / 1e6:.2f} MFLOP/token -> "
          f"{roof['roofline_tokens_per_s']:,.0f} tokens/s; raw generate {roof['raw_generate']['tokens_per_s']:,.0f}, "
          f"our rollout {roof['ours_rollout_tokens_per_s']:,.0f} tokens/s", flush=True)
    ours = summarise([r for r in runs if r["side"] == "ours"], args)
    trl = summarise([r for r in runs if r["side"] == "trl"], args)
    ratio_cps = ours["completions_per_s"] / trl["completions_per_s"]
    ratio_rss = ours["peak_rss_mb"] / trl["peak_rss_mb"]
    acc_diff = ours["heldout_accuracy"] - trl["heldout_accuracy"]
    results: dict[str, Any] = {
        "ours": ours, "trl": trl,
        "ratio_completions_per_s": ratio_cps,
        "ratio_tokens_per_s": ours["tokens_per_s"] / trl["tokens_per_s"],
        "ratio_completions_per_s_median_round": ours["completions_per_s_median_round"] / trl["completions_per_s_median_round"],
        "ratio_peak_rss_mb": ratio_rss,
        "ratio_peak_rss_mb_process": ours["peak_rss_mb_process"] / trl["peak_rss_mb_process"],
        "heldout_accuracy_diff": acc_diff,
        "targets": [
            {"target": "our completions/s >= 2.0x TRL's", "met": ratio_cps >= 2.0, "measured": f"{ratio_cps:.2f}x"},
            {"target": "our peak memory <= TRL's", "met": ratio_rss <= 1.0, "measured": f"{ratio_rss:.3f}x, end-of-training peak RSS"},
            {"target": "our held-out accuracy >= TRL's at an equal budget of completions", "met": acc_diff >= 0,
             "measured": f"{fmt_spread(ours['heldout_accuracy_spread'], 3)} vs {fmt_spread(trl['heldout_accuracy_spread'], 3)}, "
                         f"medians [min-max] over {args.repeats} seeds; one {args.num_eval_prompts}-prompt score has a binomial "
                         f"standard error of about {(trl['heldout_accuracy'] * (1 - trl['heldout_accuracy']) / args.num_eval_prompts) ** 0.5:.3f}"},
        ],
        "initial_heldout_accuracy": prof["initial_heldout_accuracy"],
        "roofline": roof, "profile": prof["profile"],
        "settings": settings(args),
        "trl_version": runs[1]["trl_version"],
        "machine": machine(), "code": code_state(), "date": datetime.now().strftime("%Y-%m-%d %H:%M"),
        "command": " ".join([".venv/bin/python", "scripts/bench_lm.py", *argv]),
        "runs": [{k: v for k, v in r.items() if k not in ("step_seconds", "full_config")} for r in runs],
    }
    results["settings"]["ours_full_config"] = runs[0]["full_config"]
    results["settings"]["trl_full_config"] = runs[1]["full_config"]
    results["differences"] = differences(results)
    results["wall_seconds"] = time.perf_counter() - start
    out.mkdir(parents=True, exist_ok=True)
    (out / "lm.json").write_text(json.dumps(results, indent=2) + "\n")
    table = markdown(results)
    (out / "lm.md").write_text(table)
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
