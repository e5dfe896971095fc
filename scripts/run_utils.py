"""What the measurement scripts share: run `grpo-lm train` or `grpo-lm classic` in a subprocess and read its outputs."""

from __future__ import annotations

import json
import math
import statistics
import subprocess
import sys
from pathlib import Path
from typing import Any

from grpo_lm.outputs import read_jsonl


def train_run(flags: list[str], run_dir: Path, *, reuse: bool = False) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """`grpo-lm train FLAGS --output_dir RUN_DIR --overwrite` (skipped with reuse if it finished); returns summary and metric rows."""
    if not (reuse and (run_dir / "summary.json").is_file()):
        cmd = [sys.executable, "-m", "grpo_lm.cli", "train", *flags, "--output_dir", str(run_dir), "--overwrite"]
        subprocess.run(cmd, check=True, stderr=subprocess.DEVNULL)
    summary = json.loads((run_dir / "summary.json").read_text())
    rows = read_jsonl(run_dir / "metrics.jsonl")
    return summary, rows


def classic_run(flags: list[str], run_dir: Path, *, curve_points: int = 100) -> dict[str, Any]:
    """`grpo-lm classic FLAGS` into RUN_DIR (reused when its summary exists); its summary plus a downsampled return curve."""
    if not (run_dir / "summary.json").is_file():
        cmd = [sys.executable, "-m", "grpo_lm.cli", "classic", *flags, "--output_dir", str(run_dir), "--overwrite", "--progress", "false"]
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    summary = json.loads((run_dir / "summary.json").read_text())
    rows = read_jsonl(run_dir / "metrics.jsonl")
    stride = max(1, len(rows) // curve_points)
    curve = [(r["env_steps"], r["return_mean_20"]) for r in rows[::stride] if r.get("return_mean_20") is not None]
    return {**summary, "curve": curve}


def save_results(out: Path, table_lines: list[str], payload: dict[str, Any]) -> str:
    """Write results.json (payload) and results.md (the markdown table) under ``out``; return the table."""
    table = "\n".join(table_lines)
    (out / "results.json").write_text(json.dumps(payload, indent=2) + "\n")
    (out / "results.md").write_text(table + "\n")
    return table


def median(values: list[float]) -> float:
    return statistics.median(values) if values else float("nan")


def median_steps_to_threshold(steps: list[int | None]) -> float | None:
    """Median env steps to the threshold over seeds; a seed that never reached it (None) sorts after every one that did,
    and a median that falls among those is None (not reached)."""
    med = statistics.median(sorted(math.inf if s is None else s for s in steps))
    return None if math.isinf(med) else med
