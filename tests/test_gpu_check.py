"""scripts/gpu_check.py runs end to end: its CPU smoke mode (--device cpu, tiny budgets) goes through every part the GPU run
goes through and writes a report whose every check passes. Slow (a few minutes on two cores: it launches seven children and
builds the warm-started model in the test's cache), so it is left out of the default suite; run it with `pytest -m slow`."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parent.parent
SCRIPT = str(ROOT / "scripts" / "gpu_check.py")


def run(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, SCRIPT, *args], capture_output=True, text=True, timeout=1200, cwd=ROOT, env=env)


@pytest.mark.slow
def test_cpu_smoke_mode_runs_every_part_and_passes(tmp_path):
    refused = run("--device", "cpu")  # out left at benchmarks/: CPU numbers must not land in benchmarks/gpu.md
    assert refused.returncode == 2 and refused.stderr.count("\n") == 1 and "--out /tmp/gpu_check" in refused.stderr
    done = run("--device", "cpu", "--out", str(tmp_path / "out"), "--work_dir", str(tmp_path / "work"), "--seeds", "1",
               "--time_budget_s", "1100")
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    report = json.loads((tmp_path / "out" / "gpu.json").read_text())
    assert report["passed"] and report["complete"] and report["settings"]["steps"] == 2
    assert not [c for c in report["checks"] if c["passed"] is False]
    fast = report["parts"]["fast path"]["models"]
    assert [m["class"] for m in fast] == ["LlamaForCausalLM"] * 3 + ["Qwen2ForCausalLM", "Qwen3ForCausalLM"]
    assert all(0 <= m["logprob_max_abs_diff"] <= m["logprob_atol"] and m["completion_tokens_compared"] > 0 for m in fast)
    preset = report["parts"]["default preset"]
    assert list(preset) == ["float32", "bfloat16 weights", "bf16 autocast"]
    for r in preset.values():
        assert r["steps_logged"] == 2 and r["num_eval_prompts"] == 8 and r["completions"] == 2 * 16 * 8
        assert 0 <= r["initial_accuracy"] <= 1 and 0 <= r["final_accuracy"] <= 1 and r["completions_per_s"] > 0 and r["peak_mb"] > 0
    assert preset["float32"]["forward"] == "grpo_lm fast_decoder"
    fsdp = report["parts"]["fsdp"]
    assert fsdp["fsdp full_shard"]["sharded_checkpoint"] and not fsdp["unsharded"]["sharded_checkpoint"]
    assert fsdp["fsdp full_shard"]["forward"] == fsdp["unsharded"]["forward"] == "the model's own (fast_decoder is off)"
    assert fsdp["peak_mb_ratio_fsdp_over_unsharded"] > 0
    md = (tmp_path / "out" / "gpu.md").read_text()
    assert "**PASS** overall" in md and "**FAIL**" not in md and report["environment"]["device_name"].startswith("CPU")
