"""The real pretrained model, where `grpo-lm fetch smollm2` has put it in the cache (slow; `make slow-test`).

Through the console script, as a user runs it: the preset configs/smollm2_sums.yaml for a few steps, on fast_decoder, with
final/ reloaded by from_pretrained and the chat template's end of turn ending the completions.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from grpo_lm.errors import ConfigError
from grpo_lm.lm.fetch import resolve_fetched

ROOT = Path(__file__).resolve().parent.parent

pytestmark = pytest.mark.slow


def fetched() -> Path | None:
    try:
        return resolve_fetched("smollm2")
    except ConfigError:
        return None


FETCHED = fetched()  # looked up in the user's cache at collection, before the suite points GRPO_LM_CACHE at a temporary one


@pytest.mark.skipif(FETCHED is None, reason="smollm2 is not in the cache: run grpo-lm fetch smollm2")
def test_the_real_model_preset_trains_and_its_final_model_reloads(tmp_path: Path) -> None:
    import os

    from transformers import AutoModelForCausalLM

    assert FETCHED is not None
    env = {**os.environ, "GRPO_LM_CACHE": str(FETCHED.parents[2])}  # <cache>/models/smollm2/model
    out = tmp_path / "run"
    done = subprocess.run([sys.executable, "-m", "grpo_lm.cli", "train", "--config", str(ROOT / "configs" / "smollm2_sums.yaml"),
                           "--max_steps", "2", "--eval_steps", "2", "--num_eval_prompts", "8", "--output_dir", str(out)],
                          capture_output=True, text=True, timeout=900, cwd=tmp_path, env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "forward: grpo_lm fast_decoder" in done.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert Path(summary["model"]) == FETCHED and summary["steps"] == 2 and summary["data"] == "sums_chat"
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    # The chat template's end of turn stops most completions well before the 16-token limit.
    assert rows[-1]["completions/clipped_ratio"] < 1.0
    model = AutoModelForCausalLM.from_pretrained(out / "final")
    assert type(model).__name__ == "LlamaForCausalLM" and model.config.vocab_size == 49152
