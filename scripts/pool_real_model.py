"""Pool the held-out accuracies of several ``bench_real_model.py --steps 50`` runs, seed by seed, per mode.

    .venv/bin/python scripts/pool_real_model.py benchmarks/real_model_50_steps/real_model.json \\
        benchmarks/real_model_50_steps_lora/real_model.json benchmarks/real_model_50_steps_seed1/real_model.json

After 10 steps (``benchmarks/real_model.json``, which times the pairs) held-out accuracy is still near 0 on both sides,
so the issue's target, held-out accuracy after the same steps >= TRL's, is judged on these longer pairs instead. Each file
holds one run per side, mode and seed; a (mode, seed) must not repeat across the files, and all must have the same
number of steps. Writes ``real_model_heldout.json`` and ``real_model_heldout.md`` under ``--out`` (default benchmarks/):
each seed's pair, the medians of each side, and whether ours is >= TRL's on the median and on every seed.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path
from typing import Any


def pairs_of(paths: list[Path]) -> tuple[dict[str, dict[int, dict[str, float]]], int, list[str]]:
    """mode -> seed -> {"ours": after, "trl": after, "before": ...}, the steps of the runs, and one source line per file."""
    pooled: dict[str, dict[int, dict[str, float]]] = {}
    steps: set[int] = set()
    sources = []
    for path in paths:
        result = json.loads(path.read_text())
        steps.add(result["args"]["steps"])
        sources.append(f"`{path}` ({result['date']}, commit {result['code']['commit'][:10]}, `{result['command']}`)")
        for mode in result["args"]["modes"]:
            block = result.get(mode, result)  # bench_real_model.py writes the full mode's keys at the top level
            for side in ("ours", "trl"):
                for run in block[side]["runs"]:
                    pair = pooled.setdefault(mode, {}).setdefault(run["seed"], {})
                    if side in pair:
                        raise SystemExit(f"{path}: {mode} seed {run['seed']} of {side} is already in an earlier file; give each once")
                    pair[side] = run["heldout_after"]
                    pair[f"{side}_before"] = run["heldout_before"]
    if len(steps) != 1:
        raise SystemExit(f"the files have different numbers of steps ({sorted(steps)}); pool runs of one length")
    return pooled, steps.pop(), sources


def summary(pooled: dict[str, dict[int, dict[str, float]]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for mode, seeds in pooled.items():
        complete = {s: p for s, p in sorted(seeds.items()) if "ours" in p and "trl" in p}
        ours, trl = [p["ours"] for p in complete.values()], [p["trl"] for p in complete.values()]
        out[mode] = {
            "seeds": list(complete), "ours_heldout_after": ours, "trl_heldout_after": trl,
            "ours_median": statistics.median(ours), "trl_median": statistics.median(trl),
            "heldout_before": sorted({p[k] for p in complete.values() for k in ("ours_before", "trl_before")}),
            "heldout_after_ge_trl": statistics.median(ours) >= statistics.median(trl),
            "ge_trl_on_every_seed": all(o >= t for o, t in zip(ours, trl)),
        }
    return out


def markdown(result: dict[str, Any]) -> str:
    lines = [f"# Real model: held-out accuracy after {result['steps']} steps, ours against TRL", "",
             "Strict held-out accuracy (`scripts/smollm2_example.py`'s held-out prompts, greedy) of SmolLM2-135M-Instruct after "
             f"{result['steps']} steps of 32 completions, one pair of runs per seed and mode. Regenerate: `{result['command']}`. Sources:", ""]
    lines += [f"- {s}" for s in result["sources"]]
    lines += ["", "| mode | seed | before (both) | ours after | TRL after | ours - TRL |", "|---|---|---|---|---|---|"]
    for mode, m in result["modes"].items():
        for seed, o, t in zip(m["seeds"], m["ours_heldout_after"], m["trl_heldout_after"]):
            lines.append(f"| {mode} | {seed} | {', '.join(f'{b:.2f}' for b in m['heldout_before'])} | {o:.2f} | {t:.2f} | {o - t:+.2f} |")
        lines.append(f"| {mode} | median | | **{m['ours_median']:.2f}** | **{m['trl_median']:.2f}** | {m['ours_median'] - m['trl_median']:+.2f} |")
    lines += ["", "Target (issue 28): held-out accuracy after the same steps >= TRL's.", ""]
    for mode, m in result["modes"].items():
        wins = sum(o >= t for o, t in zip(m["ours_heldout_after"], m["trl_heldout_after"]))
        lines.append(f"- {mode}: {'met' if m['heldout_after_ge_trl'] else '**not met**'} on the median of {len(m['seeds'])} seeds; "
                     f"ours >= TRL on {wins} of them")
    return "\n".join(lines) + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("files", nargs="+", type=Path, help="real_model.json files written by scripts/bench_real_model.py")
    parser.add_argument("--out", type=Path, default=Path("benchmarks"), help="directory for real_model_heldout.json and .md")
    args = parser.parse_args()
    missing = [str(p) for p in args.files if not p.is_file()]
    if missing:
        print(f"no such file: {', '.join(missing)}", file=sys.stderr)
        return 2
    pooled, steps, sources = pairs_of(args.files)
    result = {"steps": steps, "sources": sources, "modes": summary(pooled),
              "command": "python scripts/pool_real_model.py " + " ".join(str(p) for p in args.files)}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "real_model_heldout.json").write_text(json.dumps(result, indent=2) + "\n")
    text = markdown(result)
    (args.out / "real_model_heldout.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
