"""The newcomer path: the default preset, exactly as `make run` runs it, gains >= 20 points.

Slow (about three minutes on two cores), so it is left out of the default suite; run it with
`make slow-test` or `pytest -m slow`.
"""

import json

import pytest

from grpo_lm.cli import main


@pytest.mark.slow
def test_default_preset_gains_twenty_points(tmp_path):
    out = tmp_path / "run"
    assert main(["train", "--output_dir", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["num_eval_prompts"] >= 200
    assert 0.10 <= summary["initial_eval"]["accuracy"] <= 0.60  # the warm start leaves room for RL
    assert summary["final_eval"]["accuracy"] - summary["initial_eval"]["accuracy"] >= 0.20
    assert summary["wall_seconds"] <= 300
