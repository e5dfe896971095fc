"""Peak memory of one scoring pass (forward and backward) at real vocabularies, with and without chunked scoring.

    .venv/bin/python scripts/logprob_memory.py [--out benchmarks/logprob_memory] [--batch 16] [--length 32]

Each measurement runs in a fresh process: a randomly initialised model of the given shape scores a
batch of completions (``token_logprobs``, as the trainer's update does) and backpropagates their
sum. Peak RSS (``ru_maxrss``) is read after the backward. The increase over the RSS held just
before scoring is the part that scoring adds. The shapes are SmolLM2-135M's (Llama, vocab 49,152)
and Qwen2.5-0.5B's (Qwen2, vocab 151,936). Chunking is ``chunk_size=0`` (one [B, T, V] pass) against
the default, ``None``, which chunks by itself past 64 MiB of logits. Writes results.json and
results.md under --out, and prints the table.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

SHAPES = {
    "smollm2-135m": {"arch": "llama", "vocab_size": 49_152, "hidden_size": 576, "intermediate_size": 1536, "num_hidden_layers": 30,
                     "num_attention_heads": 9, "num_key_value_heads": 3, "tie_word_embeddings": True},
    "qwen2.5-0.5b": {"arch": "qwen2", "vocab_size": 151_936, "hidden_size": 896, "intermediate_size": 4864, "num_hidden_layers": 24,
                     "num_attention_heads": 14, "num_key_value_heads": 2, "tie_word_embeddings": True},
}

CHILD = r"""
import json, resource, sys
import psutil, torch
from transformers import LlamaConfig, LlamaForCausalLM, Qwen2Config, Qwen2ForCausalLM
from grpo_lm.lm.logprobs import auto_chunk_size, token_logprobs

shape, chunk, batch, length, prompt = json.loads(sys.argv[1])
arch = shape.pop("arch")
config_class, model_class = (LlamaConfig, LlamaForCausalLM) if arch == "llama" else (Qwen2Config, Qwen2ForCausalLM)
torch.manual_seed(0)
torch.set_num_threads(2)
model = model_class(config_class(max_position_embeddings=512, **shape)).train()
g = torch.Generator().manual_seed(0)
vocab = shape["vocab_size"]
prompt_ids = torch.randint(0, vocab, (batch, prompt), generator=g)
completion_ids = torch.randint(0, vocab, (batch, length), generator=g)
before = psutil.Process().memory_info().rss
logp, _ = token_logprobs(model, prompt_ids, torch.ones_like(prompt_ids), completion_ids, torch.ones_like(completion_ids),
                         chunk_size=chunk, group_size=4, fast=True)
logp.sum().backward()
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
print(json.dumps({"rss_before_mb": before / 2**20, "peak_rss_mb": peak / 2**20, "scoring_mb": (peak - before) / 2**20,
                  "chunk_positions": auto_chunk_size(batch, length, vocab) if chunk is None else chunk,
                  "logits_mb": batch * length * vocab * 4 / 2**20,
                  "params_m": sum(p.numel() for p in model.parameters()) / 1e6}))
"""


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="benchmarks/logprob_memory", help="directory for results.json and results.md")
    parser.add_argument("--batch", type=int, default=16, help="completions scored together (4 prompts x G 4)")
    parser.add_argument("--length", type=int, default=32, help="completion tokens each")
    parser.add_argument("--prompt", type=int, default=24, help="prompt tokens each (groups of 4 share one)")
    parser.add_argument("--layers", type=int, default=0, help="decoder layers of every shape (0: the shape's own), to isolate the head's share")
    args = parser.parse_args()
    results = []
    for name, shape in SHAPES.items():
        shape = {**shape, **({"num_hidden_layers": args.layers} if args.layers else {})}
        for chunk in (0, None):
            print(f"{name} chunk_size={chunk} ...", flush=True)
            done = subprocess.run([sys.executable, "-c", CHILD, json.dumps([dict(shape), chunk, args.batch, args.length, args.prompt])],
                                  capture_output=True, text=True, check=True)
            results.append({"shape": name, "vocab": shape["vocab_size"], "chunk_size": "auto" if chunk is None else chunk,
                            **json.loads(done.stdout.strip().splitlines()[-1])})
    layers = f"{args.layers} decoder layers" if args.layers else "each shape's own layers"
    lines = [f"batch {args.batch} completions x {args.length} tokens, prompts of {args.prompt} tokens in groups of 4, {layers}, "
             "fast_decoder, float32", "",
             "| shape | params (M) | vocab | chunk_size | positions per chunk | [B, T, V] logits (MB) | scoring adds (MB) | peak RSS (MB) |",
             "|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['shape']} | {r['params_m']:.0f} | {r['vocab']:,} | {r['chunk_size']} | {r['chunk_positions'] or 'all'} | {r['logits_mb']:.0f} | "
              f"{r['scoring_mb']:.0f} | {r['peak_rss_mb']:.0f} |" for r in results]
    table = "\n".join(lines)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps({"settings": vars(args), "results": results}, indent=2) + "\n")
    (out / "results.md").write_text(table + "\n")
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
