"""Pool the held-out accuracies of several bench_lm.py runs, seed by seed: is TRL's edge real?

    .venv/bin/python scripts/pool_lm_seeds.py benchmarks/lm_6_seeds/lm.json benchmarks/lm_seeds_6_11/lm.json

Each lm.json holds one run per side and seed. The seeds must not repeat across the files. For each
seed the script pairs our held-out accuracy with TRL's (same prompts, same order, same budget of
completions). It prints the pairs, the medians and means of each side, the wins, and a two-sided
sign test of "neither side wins more often" (ties dropped). It also prints the mean difference
with its standard error, paired by seed and unpaired. Writes nothing.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from pathlib import Path


def sign_test_p(wins: int, losses: int) -> float:
    """Two-sided exact binomial p-value of ``wins`` against ``losses`` under p = 1/2."""
    n, k = wins + losses, min(wins, losses)
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2**n
    return min(1.0, 2 * tail)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("files", nargs="+", type=Path, help="lm.json files written by scripts/bench_lm.py")
    args = parser.parse_args()
    acc: dict[str, dict[int, float]] = {"ours": {}, "trl": {}}
    for path in args.files:
        for run in json.loads(path.read_text())["runs"]:
            if run["seed"] in acc[run["side"]]:
                print(f"{path}: seed {run['seed']} of {run['side']} is already in an earlier file; give each seed once", file=sys.stderr)
                return 2
            acc[run["side"]][run["seed"]] = run["heldout_accuracy"]
    seeds = sorted(set(acc["ours"]) & set(acc["trl"]))
    diffs = [acc["ours"][s] - acc["trl"][s] for s in seeds]
    print("| seed | ours | TRL | ours - TRL |\n|---|---|---|---|")
    for s, d in zip(seeds, diffs):
        print(f"| {s} | {acc['ours'][s]:.3f} | {acc['trl'][s]:.3f} | {d:+.3f} |")
    wins, losses = sum(d > 0 for d in diffs), sum(d < 0 for d in diffs)
    ours, trl = [acc["ours"][s] for s in seeds], [acc["trl"][s] for s in seeds]
    n = len(seeds)
    paired = statistics.stdev(diffs) / math.sqrt(n) if n > 1 else float("nan")
    # The two libraries draw different random streams from one seed, so the pairing shares only the
    # prompts: the unpaired error of the difference of means is the more cautious one.
    unpaired = math.sqrt((statistics.variance(ours) + statistics.variance(trl)) / n) if n > 1 else float("nan")
    print(f"\n{n} seeds. Median: ours {statistics.median(ours):.3f}, TRL {statistics.median(trl):.3f}. "
          f"Mean: ours {statistics.mean(ours):.4f}, TRL {statistics.mean(trl):.4f}; difference {statistics.mean(diffs):+.4f}, "
          f"standard error {paired:.4f} paired by seed, {unpaired:.4f} unpaired.")
    print(f"Ours higher on {wins}, TRL higher on {losses}, ties {len(seeds) - wins - losses}; "
          f"two-sided sign test p = {sign_test_p(wins, losses):.2f}.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
