"""How many completions a second the sandboxed code reward checks: ``code_tests`` on the code task's held-out rows.

    PYTHONPATH=. .venv/bin/python scripts/code_reward_throughput.py [--completions 256] [--workers 1 2 4] [--repeats 3]

Each completion is a distinct program, run in a process of its own against its row's 7 tests: the reference answers of
the 200 held-out rows, then those answers plus 1, 2, ... (which fail every test) for the rest. Distinct programs are the
worst case for the reward, since a call runs identical ones once (a training step of the built-in model has many).
Prints, per worker count, the best of ``--repeats`` calls in completions per second, and the sandbox layers the machine
gave.
"""

from __future__ import annotations

import argparse
import os
import time

from grpo_lm.lm.tasks import builtin_task_data
from reward_fns.code_execution import Limits, run_program, run_programs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--completions", type=int, default=256)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    rows = builtin_task_data("code")["test"].to_list()
    rows = [rows[i % len(rows)] for i in range(args.completions)]
    programs = [r["code_template"].replace("{completion}", f"{r['answer']}+{i // len(rows)}") for i, r in enumerate(rows)]
    tests = [r["tests"] for r in rows]
    limits = Limits()
    layers = run_program(programs[0], tests[0], limits).layers  # also starts the namespace probe, outside the timing
    print(f"{args.completions} distinct completions, 7 tests each, {os.cpu_count()} CPUs, sandbox layers: {', '.join(layers)}")
    for workers in args.workers:
        best = float("inf")
        for _ in range(args.repeats):
            start = time.perf_counter()
            checked = run_programs(programs, tests, limits, workers=workers)
            best = min(best, time.perf_counter() - start)
        assert all(c.status == "ok" for c in checked)
        print(f"workers {workers}: {args.completions / best:.1f} completions/s ({best:.2f} s for {args.completions})")


if __name__ == "__main__":
    main()
