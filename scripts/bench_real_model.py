"""Our GRPOTrainer against TRL's on a real pretrained model: SmolLM2-135M-Instruct, the example script's task, import swapped.

    .venv/bin/grpo-lm fetch smollm2
    .venv/bin/pip install --no-deps trl==1.20.0      # the release measured; `pip install -e '.[bench]'` brings it too
    .venv/bin/python scripts/bench_real_model.py     # writes benchmarks/real_model.json and benchmarks/real_model.md

What is run: ``scripts/smollm2_example.py``'s data (single-digit sums asked four ways, "Reply with the
number only.", as chat messages; 25 pairs = 100 prompts held out) and its two reward functions
(``correct``, ``number_only``), with the same GRPOConfig options on both sides, each side's
``GRPOConfig`` and ``GRPOTrainer`` imported from its own package. Only options both libraries take
are set, and each is set explicitly, so neither side leans on a default the other lacks:
32 completions a step (4 prompts x G = 8), at most 16 new tokens (both stop at ``<|im_end|>``,
the chat template's end of turn), learning rate 1e-5 constant (LoRA: 2e-4), float32 on the CPU,
no gradient checkpointing (TRL's default would turn it on), no evaluation or saving inside training.

How it is measured, as in scripts/bench_lm.py (whose helpers this reuses):

* The runs alternate, ours then TRL, ``pairs`` times, each a fresh child process with the same
  threads and environment; pair p uses seed ``seed + p`` on both sides.
* **completions/s**: completions sampled over the sum of the training steps' wall times (ours: the
  ``step_time`` metric; TRL: a callback from ``on_step_begin`` to ``on_step_end``).
* **Peak RSS**: the child's ``ru_maxrss`` at the end of its last training step. It includes the
  held-out evaluation before training, which is the same code on both sides.
* **Held-out accuracy**, before and after: ``grpo_lm.lm.evaluation.evaluate`` on the 100 held-out
  prompts, greedy, strict (the reply, stripped, is the sum and nothing else), on each side's
  in-memory model in its own child.
* **LoRA** (``lora`` in the JSON): the same, with ``peft_config=LoraConfig(r=16, lora_alpha=32)`` on
  all seven projections, given to both trainers.
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from dataclasses import asdict, dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

from bench_lm import code_state, launch, machine, spread, step_clock  # standard library only: the parent stays free of torch

ROOT = Path(__file__).resolve().parent.parent
LORA_TARGETS = ["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"]


@dataclass
class BenchArgs:
    """Options of scripts/bench_real_model.py (both sides get the same unless a field says otherwise)."""

    steps: int = 10
    """Optimizer steps per run, one generation round each (TRL takes about 30 s a step here: 3 pairs of both modes take about an hour)."""
    pairs: int = 3
    """Runs per side and mode, alternating ours, TRL, ours, TRL, ..."""
    seed: int = 0
    """Pair p uses seed + p on both sides."""
    modes: list[str] = field(default_factory=lambda: ["full", "lora"])
    """full: every weight trains; lora: a LoRA adapter (peft) on the frozen model."""
    learning_rate: float = 1e-5
    """AdamW learning rate of the full fine-tune (the example's), constant."""
    lora_learning_rate: float = 2e-4
    """AdamW learning rate of the adapter (the example's --use_peft), constant."""
    lora_r: int = 16
    """LoRA rank."""
    lora_alpha: int = 32
    """LoRA alpha (scaling alpha / r)."""
    threads: int = 2
    """torch.set_num_threads in every child."""
    model: str = "smollm2"
    """A model `grpo-lm fetch` brings; both sides load its converted directory."""
    work_dir: str = "runs/bench_real_model"
    """Run outputs, specs and one log per child."""
    out: str = "benchmarks"
    """Directory that gets real_model.json and real_model.md."""


def shared_options(args: BenchArgs, mode: str, seed: int, run_dir: str) -> dict[str, Any]:
    """The GRPOConfig keywords both libraries take, every one given: the script is the same on both sides."""
    return {
        "output_dir": run_dir, "seed": seed, "max_steps": args.steps,
        "per_device_train_batch_size": 32, "num_generations": 8, "max_completion_length": 16,
        "learning_rate": args.lora_learning_rate if mode == "lora" else args.learning_rate, "lr_scheduler_type": "constant",
        "warmup_steps": 0, "weight_decay": 0.0, "max_grad_norm": 1.0,
        "loss_type": "dapo", "beta": 0.0, "epsilon": 0.2, "num_iterations": 1, "scale_rewards": "group",
        "temperature": 1.0, "top_p": 1.0, "top_k": 0, "generation_kwargs": {"min_new_tokens": 1},
        "use_cpu": True, "bf16": False, "gradient_checkpointing": False, "model_init_kwargs": {"dtype": "float32"},
        "logging_steps": 1, "eval_strategy": "no", "save_steps": 10_000, "report_to": "none",
    }


def run_child(spec: dict[str, Any]) -> dict[str, Any]:
    """One training run in this process: ``spec["side"]`` picks whose GRPOConfig and GRPOTrainer are imported."""
    import torch

    args, side, mode = BenchArgs(**spec["args"]), spec["side"], spec["mode"]
    torch.set_num_threads(args.threads)
    sys.path.insert(0, str(ROOT / "scripts"))
    from peft import LoraConfig
    from smollm2_example import correct, number_only, split
    from transformers import AutoTokenizer

    from grpo_lm.lm.evaluation import evaluate
    from grpo_lm.lm.fetch import resolve_fetched
    from grpo_lm.outputs import peak_memory_mb

    if side == "trl":
        import trl
        from trl import GRPOConfig, GRPOTrainer
    else:
        from grpo_lm import GRPOConfig, GRPOTrainer

    train_dataset, eval_dataset = split()
    model_path = str(resolve_fetched(args.model))  # one line naming `grpo-lm fetch` if it is missing or damaged
    counts = {"completions": 0, "tokens": 0}

    def counted(fn: Any) -> Any:
        def reward(completions: list[Any], completion_ids: list[list[int]], **kwargs: Any) -> list[float]:
            if fn is correct:  # count each completion once (the first reward function sees every one)
                counts["completions"] += len(completions)
                counts["tokens"] += sum(len(ids) for ids in completion_ids)
            return fn(completions=completions, completion_ids=completion_ids, **kwargs)

        reward.__name__ = fn.__name__
        return reward

    options = shared_options(args, mode, spec["seed"], spec["run_dir"])
    if side == "trl":
        options |= {"disable_tqdm": True, "save_strategy": "no"}
    else:
        options |= {"overwrite": True}
    peft_config = (LoraConfig(r=args.lora_r, lora_alpha=args.lora_alpha, lora_dropout=0.0, target_modules=LORA_TARGETS, task_type="CAUSAL_LM")
                   if mode == "lora" else None)
    tokenizer = AutoTokenizer.from_pretrained(model_path)
    clock = step_clock()
    trainer = GRPOTrainer(model=model_path, reward_funcs=[counted(correct), counted(number_only)], args=GRPOConfig(**options),
                          train_dataset=train_dataset, processing_class=tokenizer, peft_config=peft_config,
                          **({"callbacks": [clock]} if side == "trl" else {}))
    rows = eval_dataset.to_list()
    before = evaluate(trainer.model, tokenizer, rows, max_completion_length=16)["accuracy"]
    start = time.perf_counter()
    trainer.train()
    wall = time.perf_counter() - start
    if side == "trl":
        step_seconds, peak = clock.seconds, clock.rss
        rewards = [r["reward"] for r in trainer.state.log_history if "reward" in r]
        version = trl.__version__
    else:
        from grpo_lm.outputs import read_jsonl

        metrics = read_jsonl(Path(spec["run_dir"]) / "metrics.jsonl")
        step_seconds, peak = [r["step_time"] for r in metrics], metrics[-1]["memory/peak_mb"]
        rewards = [r["reward"] for r in metrics]
        version = None
    model = trainer.accelerator.unwrap_model(trainer.model)
    after = evaluate(model, tokenizer, rows, max_completion_length=16)["accuracy"]
    return {
        "train_seconds": sum(step_seconds), "train_call_seconds": wall, "step_seconds": step_seconds,
        "completions": counts["completions"], "completion_tokens": counts["tokens"],
        "peak_rss_mb": peak, "rss_mb_at_exit": peak_memory_mb(),
        "heldout_before": before, "heldout_after": after,
        "train_reward_first5": statistics.mean(rewards[:5]), "train_reward_last5": statistics.mean(rewards[-5:]),
        "trl_version": version,
    }


def side_summary(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """One side's medians over its runs, with min and max, and the runs themselves."""
    cps = [r["completions"] / r["train_seconds"] for r in runs]
    return {
        "completions_per_s": statistics.median(cps), "completions_per_s_spread": spread(cps),
        "seconds_per_step": statistics.median(statistics.median(r["step_seconds"]) for r in runs),
        "mean_completion_tokens": statistics.median(r["completion_tokens"] / r["completions"] for r in runs),
        "peak_rss_mb": statistics.median(r["peak_rss_mb"] for r in runs), "peak_rss_mb_spread": spread([r["peak_rss_mb"] for r in runs]),
        "heldout_before": statistics.median(r["heldout_before"] for r in runs),
        "heldout_after": statistics.median(r["heldout_after"] for r in runs),
        "heldout_after_spread": spread([r["heldout_after"] for r in runs]),
        "runs": [{k: v for k, v in r.items() if k != "step_seconds"} for r in runs],
    }


def compare(runs: list[dict[str, Any]], model: str, trl_version: str) -> dict[str, Any]:
    """The issue's keys for one mode: both sides, their ratios, the pairs, and whether each target is met."""
    ours = side_summary([r for r in runs if r["side"] == "ours"])
    trl = side_summary([r for r in runs if r["side"] == "trl"])
    ratio_cps, ratio_rss = ours["completions_per_s"] / trl["completions_per_s"], ours["peak_rss_mb"] / trl["peak_rss_mb"]
    return {
        "trl_version": trl_version, "model": model, "ours": ours, "trl": trl,
        "ratio_completions_per_s": ratio_cps, "ratio_peak_rss_mb": ratio_rss, "pairs": len(ours["runs"]),
        "targets": {"completions_per_s_ge_3x": ratio_cps >= 3.0, "peak_rss_le_0.6x": ratio_rss <= 0.6,
                    "heldout_after_ge_trl": ours["heldout_after"] >= trl["heldout_after"]},
    }


def markdown(results: dict[str, Any]) -> str:
    a = results["args"]
    lines = [f"# Real model: grpo-lm vs TRL {results['trl_version']} on SmolLM2-135M-Instruct", "",
             f"{results['date']}, {results['machine']['cpu']} ({results['machine']['cores']} cores), torch {results['machine']['torch']}, "
             f"transformers {results['machine']['transformers']}, {a['threads']} threads, float32. `scripts/smollm2_example.py`'s task and "
             f"rewards, {a['steps']} steps of 32 completions (4 prompts x 8), at most 16 tokens; {a['pairs']} runs per side, alternating. "
             f"Regenerate: `{results['command']}` ({results['wall_seconds'] / 60:.0f} min). Code: commit {results['code']['commit'][:10]}.", "",
             "| mode | side | completions/s, median [min-max] | s per step | tokens per completion | peak RSS MB | "
             "held-out before -> after (median; after: min-max) |",
             "|---|---|---|---|---|---|---|"]
    for mode in a["modes"]:
        r = results[mode]
        for name, s in (("ours", r["ours"]), (f"TRL {results['trl_version']}", r["trl"])):
            sp, hs = s["completions_per_s_spread"], s["heldout_after_spread"]
            lines.append(f"| {mode} | {name} | {sp['median']:.2f} [{sp['min']:.2f}-{sp['max']:.2f}] | {s['seconds_per_step']:.1f} | "
                         f"{s['mean_completion_tokens']:.1f} | {s['peak_rss_mb']:,.0f} | {s['heldout_before']:.2f} -> {s['heldout_after']:.2f} "
                         f"[{hs['min']:.2f}-{hs['max']:.2f}] |")
        lines.append(f"| {mode} | ours / TRL | **{r['ratio_completions_per_s']:.2f}x** | | | **{r['ratio_peak_rss_mb']:.2f}x** | "
                     f"{r['ours']['heldout_after'] - r['trl']['heldout_after']:+.2f} |")
    lines += ["", "Targets (issue 28): completions/s >= 3.0x TRL's, peak RSS <= 0.6x, held-out accuracy after the same steps >= TRL's.", ""]
    for mode in a["modes"]:
        met = ", ".join(f"{k} {'met' if v else '**not met**'}" for k, v in results[mode]["targets"].items())
        lines.append(f"- {mode}: {met}")
    if a["steps"] < 50:  # too short for the held-out figures to mean anything
        lines += ["", f"After {a['steps']} steps held-out accuracy is still noise on both sides; the held-out target is judged on "
                      "50-step pairs, seed by seed: [real_model_heldout.md](real_model_heldout.md) (`scripts/pool_real_model.py`)."]
    lines += ["", "## Runs", "", "| mode | pair | side | seed | train s | completions/s | peak RSS MB | held-out before -> after | "
              "train reward first 5 -> last 5 |",
              "|---|---|---|---|---|---|---|---|---|"]
    for mode in a["modes"]:
        for r in results[mode]["ours"]["runs"] + results[mode]["trl"]["runs"]:
            lines.append(f"| {mode} | {r['pair']} | {r['side']} | {r['seed']} | {r['train_seconds']:.0f} | "
                         f"{r['completions'] / r['train_seconds']:.2f} | "
                         f"{r['peak_rss_mb']:,.0f} | {r['heldout_before']:.2f} -> {r['heldout_after']:.2f} | "
                         f"{r['train_reward_first5']:.2f} -> {r['train_reward_last5']:.2f} |")
    return "\n".join(lines) + "\n"


def parse(argv: list[str]) -> BenchArgs:
    """--field value for every BenchArgs field (modes: comma-separated)."""
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for name, default in asdict(BenchArgs()).items():
        kind = (lambda s: s.split(",")) if isinstance(default, list) else type(default)
        parser.add_argument(f"--{name}", type=kind, default=default)
    return BenchArgs(**vars(parser.parse_args(argv)))


def main(argv: list[str]) -> int:
    if argv[:1] == ["child"]:
        spec = json.loads(Path(argv[1]).read_text())
        Path(spec["result"]).write_text(json.dumps(run_child(spec), indent=2))
        return 0
    args = parse(argv)
    work, started = (ROOT / args.work_dir).resolve(), time.perf_counter()
    results: dict[str, Any] = {"args": asdict(args)}
    trl_version = ""
    for mode in args.modes:
        runs = []
        for pair in range(args.pairs):
            for side in ("ours", "trl"):
                name, seed = f"{mode}-{side}-{pair}", args.seed + pair
                spec = {"args": asdict(args), "side": side, "mode": mode, "seed": seed, "run_dir": str(work / "runs" / name)}
                t = time.perf_counter()
                try:
                    run = {"side": side, "pair": pair, "seed": seed, **launch(spec, work, name, args.threads, script=Path(__file__))}
                except RuntimeError as exc:  # the child's log ends with its one-line error (e.g. the model is not fetched)
                    print(exc, file=sys.stderr)
                    return 2
                trl_version = run["trl_version"] or trl_version
                print(f"{name}: {run['completions'] / run['train_seconds']:.2f} completions/s, {statistics.median(run['step_seconds']):.1f} s/step, "
                      f"peak {run['peak_rss_mb']:,.0f} MB, held-out {run['heldout_before']:.2f} -> {run['heldout_after']:.2f} "
                      f"({time.perf_counter() - t:.0f} s)", flush=True)
                runs.append(run)
        results[mode] = compare(runs, args.model, trl_version)
    full = results.get("full", results[args.modes[0]])
    payload = {key: full[key] for key in ("trl_version", "model", "ours", "trl", "ratio_completions_per_s", "ratio_peak_rss_mb", "pairs", "targets")}
    payload |= {mode: results[mode] for mode in args.modes if mode != "full"}
    payload |= {"args": asdict(args), "date": datetime.now().strftime("%Y-%m-%d"), "machine": machine(), "code": code_state(),
                "command": " ".join(["python scripts/bench_real_model.py", *argv]), "wall_seconds": time.perf_counter() - started}
    out = ROOT / args.out
    (out / "real_model.json").write_text(json.dumps(payload, indent=2) + "\n")
    (out / "real_model.md").write_text(markdown({**payload, "full": full}))
    print((out / "real_model.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
