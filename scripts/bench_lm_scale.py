"""Our LM trainer against TRL's GRPOTrainer at four model sizes: completions/s, peak memory and the share of the roofline.

    .venv/bin/pip install -e '.[bench]'
    .venv/bin/python scripts/bench_lm_scale.py      # writes benchmarks/lm_scale.json, lm_scale.md and lm_scale.png

The sizes (:data:`SIZES`) run from the built-in 1M-parameter Llama to a Qwen2.5-0.5B shape. Every
model is randomly initialised. The built-in model keeps its character tokenizer; the others get a
byte-level BPE tokenizer trained here with ``tokenizers`` on a synthetic corpus, topped up with
added tokens to the shape's vocabulary size. Speed does not depend on what the weights know,
because every completion has the same length on both sides: ``generation_kwargs={"min_new_tokens":
T}`` with ``max_completion_length`` T, on our side and on TRL's. So both sides sample, score and
backpropagate the same number of tokens.

At each size the runs alternate, ours then TRL, ``pairs`` times, each in a fresh child process
with the same thread count (see ``bench_lm.launch``). A run trains ``steps`` generation steps of
``prompts`` × G completions, with the reward ``sum(completion_ids) % 5`` so that groups have
spread, β = 0, μ = 1 and ``loss_type`` grpo. The first step is a warm-up and is left out of the
timing. Throughput is completions over the summed wall time of the remaining steps, from
generation to the end of the optimizer update. Peak memory is the child's ``ru_maxrss`` after its
last step. The roofline share is FLOP/s done over the best measured float32 matmul FLOP/s. FLOPs
per completion token are counted as 4 × ``bench_lm.flops_per_token`` at the mean context: one
forward to sample, one to score and a backward of two. Prompt tokens are left out of that count.
"""

from __future__ import annotations

import json
import random
import statistics
import sys
import time
from dataclasses import asdict, dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_lm  # noqa: E402  (a sibling script: its launch, roofline and machine helpers)


@dataclass(frozen=True)
class Size:
    """One rung of the ladder: the model's shape and the run's batch."""

    name: str
    arch: str
    """llama or qwen2."""
    vocab: int
    """0: the built-in model's character tokenizer."""
    hidden: int
    intermediate: int
    layers: int
    heads: int
    kv_heads: int
    pairs: int
    steps: int
    prompts: int
    generations: int
    completion_tokens: int
    note: str = ""


SIZES = (
    Size("builtin-1m", "llama", 0, 128, 512, 4, 4, 4, pairs=5, steps=21, prompts=16, generations=8, completion_tokens=8),
    Size("llama-25m", "llama", 8192, 512, 1376, 8, 8, 8, pairs=3, steps=9, prompts=8, generations=8, completion_tokens=16),
    Size("smollm2-135m", "llama", 49_152, 576, 1536, 30, 9, 3, pairs=2, steps=5, prompts=4, generations=4, completion_tokens=32),
    Size("qwen2.5-0.5b-6-layers", "qwen2", 151_936, 896, 4864, 6, 14, 2, pairs=2, steps=4, prompts=4, generations=4, completion_tokens=32,
         note="Qwen2.5-0.5B's width, heads and vocabulary with 6 of its 24 layers, so that a pair fits this CPU's time"),
)
PROMPT_WORDS = 6
THREADS = 2


def corpus(n_words: int, seed: int = 0) -> list[str]:
    """Synthetic text: words of 2-9 letters, weighted towards a few hundred common ones so that BPE finds merges."""
    rng = random.Random(seed)
    letters = "abcdefghijklmnopqrstuvwxyz"
    common = ["".join(rng.choice(letters) for _ in range(rng.randint(2, 9))) for _ in range(400)]
    words = [rng.choice(common) if rng.random() < 0.5 else "".join(rng.choice(letters) for _ in range(rng.randint(2, 9)))
             for _ in range(n_words)]
    return [" ".join(words[i:i + 16]) for i in range(0, n_words, 16)]


def bpe_tokenizer(vocab: int) -> Any:
    """A byte-level BPE trained on :func:`corpus`, with EOS and pad, topped up with added tokens to exactly ``vocab`` entries."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    backend = Tokenizer(models.BPE())
    backend.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    backend.decoder = decoders.ByteLevel()
    backend.train_from_iterator(corpus(400_000), trainers.BpeTrainer(vocab_size=vocab, special_tokens=["<pad>", "<eos>"],
                                                                     initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), show_progress=False))
    tokenizer = PreTrainedTokenizerFast(tokenizer_object=backend, pad_token="<pad>", eos_token="<eos>", model_max_length=512)
    if len(tokenizer) < vocab:
        tokenizer.add_tokens([f"<fill{i}>" for i in range(vocab - len(tokenizer))])
    return tokenizer


def run_build(spec: dict[str, Any]) -> dict[str, Any]:
    """Build and save one size's model and tokenizer, and the prompts both sides train on."""
    import torch
    from transformers import LlamaConfig, LlamaForCausalLM, Qwen2Config, Qwen2ForCausalLM

    from grpo_lm.lm.tiny_model import build_model, build_tokenizer

    size = Size(**spec["size"])
    path = Path(spec["model_path"])
    start = time.perf_counter()
    if size.vocab == 0:
        tokenizer = build_tokenizer()
        model = build_model(tokenizer, seed=0)
    else:
        tokenizer = bpe_tokenizer(size.vocab)
        config_class, model_class = (LlamaConfig, LlamaForCausalLM) if size.arch == "llama" else (Qwen2Config, Qwen2ForCausalLM)
        config = config_class(vocab_size=len(tokenizer), hidden_size=size.hidden, intermediate_size=size.intermediate,
                              num_hidden_layers=size.layers, num_attention_heads=size.heads, num_key_value_heads=size.kv_heads,
                              max_position_embeddings=512, tie_word_embeddings=True, pad_token_id=tokenizer.pad_token_id,
                              eos_token_id=tokenizer.eos_token_id, bos_token_id=None)
        torch.manual_seed(0)
        model = model_class(config)
    model.save_pretrained(path)
    tokenizer.save_pretrained(path)
    rng = random.Random(1)
    words = " ".join(corpus(20_000, seed=2)).split()
    text = [" ".join(rng.choice(words) for _ in range(PROMPT_WORDS)) + " ->" for _ in range(256)]
    if size.vocab == 0:
        text = [f"{rng.randint(0, 99)}+{rng.randint(0, 99)}=" for _ in range(256)]
    Path(spec["prompts_file"]).write_text(json.dumps([{"prompt": t} for t in text]))
    prompt_tokens = statistics.mean(len(ids) for ids in tokenizer(text, add_special_tokens=False)["input_ids"])
    context = prompt_tokens + size.completion_tokens / 2
    n_non_embedding = bench_lm.non_embedding_params(model)
    return {"params": sum(p.numel() for p in model.parameters()), "vocab": len(tokenizer), "prompt_tokens": prompt_tokens,
            "train_flops_per_completion_token": 4 * bench_lm.flops_per_token(n_non_embedding, size.hidden, size.layers, len(tokenizer), context),
            "build_seconds": time.perf_counter() - start}


def spread_reward(completion_ids: list[list[int]], **kwargs: Any) -> list[float]:
    """A reward with spread in every group, whatever the weights: the completion's token ids summed, mod 5."""
    return [float(sum(ids) % 5) for ids in completion_ids]


def run_ours(spec: dict[str, Any]) -> dict[str, Any]:
    import torch
    from datasets import Dataset

    from grpo_lm import GRPOConfig, GRPOTrainer

    torch.set_num_threads(THREADS)
    size = Size(**spec["size"])
    batch = size.prompts * size.generations
    args = GRPOConfig(output_dir=spec["run_dir"], overwrite=True, seed=0, use_cpu=True, bf16=False, per_device_train_batch_size=batch,
                      num_generations=size.generations, max_completion_length=size.completion_tokens,
                      generation_kwargs={"min_new_tokens": size.completion_tokens}, max_prompt_length=128, max_steps=size.steps,
                      loss_type="grpo", beta=0.0, learning_rate=1e-5, warmup_steps=0, lr_scheduler_type="constant", logging_steps=1,
                      report_to="none", eval_strategy="no", num_eval_prompts=1, save_steps=0, log_completions_steps=0)
    rows = json.loads(Path(spec["prompts_file"]).read_text())
    trainer = GRPOTrainer(model=spec["model_path"], reward_funcs=spread_reward, args=args, train_dataset=Dataset.from_list(rows),
                          log=lambda *_: None)
    trainer.train()
    metrics = [json.loads(line) for line in (Path(spec["run_dir"]) / "metrics.jsonl").read_text().splitlines()]
    return {"step_seconds": [m["step_time"] for m in metrics], "peak_rss_mb": metrics[-1]["memory/peak_mb"],
            "completion_tokens": [m["completions/mean_length"] * batch for m in metrics],
            "forward": "fast_decoder" if trainer.sampler.fast else "own"}


def run_trl(spec: dict[str, Any]) -> dict[str, Any]:
    import torch

    torch.set_num_threads(THREADS)
    import trl
    from datasets import Dataset
    from transformers import AutoTokenizer

    size = Size(**spec["size"])
    tokens: list[int] = []

    def reward(completion_ids: list[list[int]], **kwargs: Any) -> list[float]:
        tokens.append(sum(len(ids) for ids in completion_ids))
        return spread_reward(completion_ids)

    clock = bench_lm.step_clock()
    batch = size.prompts * size.generations
    config = trl.GRPOConfig(output_dir=spec["run_dir"], seed=0, use_cpu=True, bf16=False, fp16=False, activation_checkpointing=False,
                            model_init_kwargs={"dtype": torch.float32}, per_device_train_batch_size=batch, gradient_accumulation_steps=1,
                            steps_per_generation=1, num_generations=size.generations, max_completion_length=size.completion_tokens,
                            generation_kwargs={"min_new_tokens": size.completion_tokens}, max_steps=size.steps, temperature=1.0,
                            top_p=1.0, top_k=0, loss_type="grpo", beta=0.0, learning_rate=1e-5, lr_scheduler_type="constant",
                            logging_steps=1, save_strategy="no", eval_strategy="no", report_to="none", disable_tqdm=True)
    rows = json.loads(Path(spec["prompts_file"]).read_text())
    trainer = trl.GRPOTrainer(model=spec["model_path"], reward_funcs=reward, args=config, train_dataset=Dataset.from_list(rows),
                              processing_class=AutoTokenizer.from_pretrained(spec["model_path"]), callbacks=[clock])
    trainer.train()
    return {"step_seconds": clock.seconds, "peak_rss_mb": clock.rss, "completion_tokens": tokens, "trl_version": trl.__version__}


def run_roofline(spec: dict[str, Any]) -> dict[str, Any]:
    import torch

    torch.set_num_threads(THREADS)
    return {"matmul_gflops": max(bench_lm.matmul_gflops(n) for n in (512, 1024, 2048))}


def child(spec_path: Path) -> int:
    spec = json.loads(spec_path.read_text())
    run = {"build": run_build, "ours": run_ours, "trl": run_trl, "roofline": run_roofline}[spec["kind"]]
    Path(spec["result"]).write_text(json.dumps(run(spec)))
    return 0


def side_summary(run: dict[str, Any], size: Size, flops_per_token: float, peak_gflops: float) -> dict[str, Any]:
    """A run's throughput and memory, the warm-up step left out."""
    seconds = sum(run["step_seconds"][1:])
    completions = (len(run["step_seconds"]) - 1) * size.prompts * size.generations
    tokens_per_s = completions * size.completion_tokens / seconds
    return {"completions_per_s": completions / seconds, "tokens_per_s": tokens_per_s, "peak_rss_mb": run["peak_rss_mb"],
            "peak_rss_mb_process": run["peak_rss_mb_process"], "step_seconds": run["step_seconds"],
            "roofline_pct": 100 * tokens_per_s * flops_per_token / (peak_gflops * 1e9)}


def markdown(result: dict[str, Any]) -> str:
    lines = [f"# Ours against TRL {result['trl_version']} at four sizes", "",
             f"`{result['command']}` on {result['date']} ({result['machine']['cpu']}, {THREADS} torch threads, float32), commit "
             f"{result['code']['commit'][:7]}. Peak float32 matmul: {result['matmul_gflops']:.1f} GFLOP/s. Method: the docstring of "
             "`scripts/bench_lm_scale.py`.", "",
             "| size | params (M) | vocab | batch | completions/s ours | TRL | ours ÷ TRL | peak RSS MB ours | TRL | ours ÷ TRL | "
             "roofline % ours | TRL | pairs |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in result["sizes"]:
        o, t = s["median"]["ours"], s["median"]["trl"]
        lines.append(f"| {s['name']} | {s['params'] / 1e6:.1f} | {s['vocab']:,} | {s['batch']} | {o['completions_per_s']:.1f} | "
                     f"{t['completions_per_s']:.1f} | **{s['ratio_completions_per_s']:.2f}×** | {o['peak_rss_mb']:.0f} | {t['peak_rss_mb']:.0f} | "
                     f"**{s['ratio_peak_rss_mb']:.2f}×** | {o['roofline_pct']:.1f} | {t['roofline_pct']:.1f} | {len(s['pairs'])} |")
    lines += ["", "Medians over the pairs; each pair's ratios are in `lm_scale.json`. Batch is prompts × G × completion tokens."]
    lines += [f"- {s['name']}: {s['note']}" for s in result["sizes"] if s["note"]]
    return "\n".join(lines) + "\n"


def plot(result: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    params = [s["params"] for s in result["sizes"]]
    for side, color in (("ours", "tab:blue"), ("trl", "tab:orange")):
        ax.plot(params, [s["median"][side]["completions_per_s"] for s in result["sizes"]], marker="o", color=color,
                label="grpo-lm" if side == "ours" else f"TRL {result['trl_version']}")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("parameters")
    ax.set_ylabel("completions / s (training)")
    ax.set_title("GRPO training throughput on a 2-core CPU")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str]) -> int:
    if len(argv) > 1 and argv[1] == "child":
        return child(Path(argv[2]))
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default=str(bench_lm.ROOT / "benchmarks"), help="where lm_scale.json, .md and .png go")
    parser.add_argument("--work_dir", default=str(bench_lm.ROOT / "runs" / "bench_lm_scale"), help="models, runs and child logs")
    parser.add_argument("--sizes", default=",".join(s.name for s in SIZES), help="comma-separated names from SIZES")
    parser.add_argument("--pairs", type=int, default=0, help="pairs at every size (0: each size's own, 5 / 3 / 2 / 2)")
    parser.add_argument("--steps", type=int, default=0, help="steps per run, the warm-up included (0: each size's own)")
    opts = parser.parse_args(argv[1:])
    out, work = Path(opts.out), Path(opts.work_dir)
    script = Path(__file__)
    chosen = [s for s in SIZES if s.name in opts.sizes.split(",")]
    overrides = {k: v for k, v in (("pairs", opts.pairs), ("steps", opts.steps)) if v}
    chosen = [Size(**{**asdict(s), **overrides}) for s in chosen]
    peak = bench_lm.launch({"kind": "roofline"}, work, "roofline", THREADS, script)["matmul_gflops"]
    sizes = []
    trl_version = ""
    for size in chosen:
        model_path, prompts_file = work / "models" / size.name, work / f"{size.name}.prompts.json"
        print(f"{size.name}: building ...", flush=True)
        built = bench_lm.launch({"kind": "build", "size": asdict(size), "model_path": str(model_path), "prompts_file": str(prompts_file)},
                                work, f"{size.name}-build", THREADS, script)
        pairs = []
        for r in range(size.pairs):
            pair = {}
            for side in ("ours", "trl"):
                print(f"{size.name}: pair {r + 1}/{size.pairs}, {side} ...", flush=True)
                spec = {"kind": side, "size": asdict(size), "model_path": str(model_path), "prompts_file": str(prompts_file),
                        "run_dir": str(work / "runs" / f"{size.name}-{side}-{r}")}
                run = bench_lm.launch(spec, work, f"{size.name}-{side}-{r}", THREADS, script)
                trl_version = run.get("trl_version", trl_version)
                pair[side] = side_summary(run, size, built["train_flops_per_completion_token"], peak)
                if side == "ours":
                    pair[side]["forward"] = run["forward"]
            pair["ratio_completions_per_s"] = pair["ours"]["completions_per_s"] / pair["trl"]["completions_per_s"]
            pair["ratio_peak_rss_mb"] = pair["ours"]["peak_rss_mb"] / pair["trl"]["peak_rss_mb"]
            print(f"  {pair['ratio_completions_per_s']:.2f}x completions/s, {pair['ratio_peak_rss_mb']:.2f}x peak RSS", flush=True)
            pairs.append(pair)
        median = {side: {k: statistics.median(p[side][k] for p in pairs) for k in ("completions_per_s", "peak_rss_mb", "roofline_pct")}
                  for side in ("ours", "trl")}
        sizes.append({"name": size.name, "params": built["params"], "vocab": built["vocab"], "note": size.note,
                      "batch": f"{size.prompts} × {size.generations} × {size.completion_tokens}", "shape": asdict(size),
                      "ratio_completions_per_s": statistics.median(p["ratio_completions_per_s"] for p in pairs),
                      "ratio_peak_rss_mb": statistics.median(p["ratio_peak_rss_mb"] for p in pairs),
                      "median": median, "pairs": pairs, "build": built})
    result = {"trl_version": trl_version, "date": datetime.now().isoformat(timespec="minutes"), "machine": bench_lm.machine(),
              "code": bench_lm.code_state(), "command": " ".join(["scripts/bench_lm_scale.py", *argv[1:]]), "matmul_gflops": peak,
              "flops_note": "4 x bench_lm.flops_per_token per completion token (sample, score, backward of two)", "sizes": sizes}
    out.mkdir(parents=True, exist_ok=True)
    (out / "lm_scale.json").write_text(json.dumps(result, indent=2) + "\n")
    (out / "lm_scale.md").write_text(markdown(result))
    plot(result, out / "lm_scale.png")
    print(markdown(result))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
