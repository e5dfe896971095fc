"""Data parallel: 2 CPU processes (torchrun, gloo) train exactly as 1 process with 2 accumulation steps."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from support import write

from grpo_lm.config import GRPOConfig
from grpo_lm.errors import ConfigError
from grpo_lm.lm.distributed import local_shards, seeded_sampling, shard_seed

STEPS = 2
ARGS = ["--reward_funcs", "char_credit", "--prompts_per_step", "4", "--num_generations", "4", "--max_steps", str(STEPS),
        "--max_completion_length", "4", "--learning_rate", "1e-3", "--warmup_steps", "0", "--eval_strategy", "no",
        "--num_eval_prompts", "4", "--save_steps", "0", "--device", "cpu", "--log_completions_steps", "1", "--logging_steps", "1"]
# --logging_steps 1 (TRL's default is 10): a metrics row every step, compared step by step.


def run_cli(tiny_model_dir: Path, data: Path, out: Path, *extra: str, processes: int = 1) -> subprocess.CompletedProcess:
    launcher = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={processes}"] if processes > 1 else [sys.executable]
    cmd = [*launcher, "-m", "grpo_lm.cli", "train", "--model_name_or_path", str(tiny_model_dir), "--dataset_name", str(data),
           *ARGS, "--output_dir", str(out), *extra]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(Path(__file__).parent.parent)}
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)


def test_local_shards_split_whole_prompts_in_order():
    rows = list(range(8))
    one = [s for _, s in local_shards(rows, num_processes=1, process_index=0, accumulation_steps=4)]
    two = [s for p in (0, 1) for _, s in local_shards(rows, num_processes=2, process_index=p, accumulation_steps=2)]
    assert one == two == [[0, 1], [2, 3], [4, 5], [6, 7]]
    assert [k for k, _ in local_shards(rows, 4, 3, 1)] == [3]
    with pytest.raises(ValueError):
        local_shards(rows, num_processes=3, process_index=0, accumulation_steps=1)


def test_shard_seeds_are_distinct_and_pure():
    seeds = {shard_seed(0, step, shard, r) for step in range(20) for shard in range(8) for r in range(3)}
    assert len(seeds) == 20 * 8 * 3
    assert shard_seed(5, 3, 1) == shard_seed(5, 3, 1) != shard_seed(6, 3, 1)


def test_seeded_sampling_leaves_the_run_stream_alone():
    torch.manual_seed(0)
    expected = torch.rand(3)
    torch.manual_seed(0)
    with seeded_sampling(123, torch.device("cpu")):
        a = torch.rand(2)
    with seeded_sampling(123, torch.device("cpu")):
        b = torch.rand(2)
    assert torch.equal(a, b)
    assert torch.equal(torch.rand(3), expected)  # as if the blocks had not run


def test_accumulation_must_divide_the_prompts():
    with pytest.raises(ConfigError, match="gradient_accumulation_steps: must divide prompts_per_step"):
        GRPOConfig(prompts_per_step=6, gradient_accumulation_steps=4)
    with pytest.raises(ConfigError, match="dynamic_sampling"):
        GRPOConfig(dynamic_sampling=True, gradient_accumulation_steps=2)


def test_two_processes_make_the_update_of_one_with_accumulation(tiny_model_dir, sevens_jsonl, tmp_path):
    one = run_cli(tiny_model_dir, sevens_jsonl, tmp_path / "one", "--gradient_accumulation_steps", "2")
    two = run_cli(tiny_model_dir, sevens_jsonl, tmp_path / "two", processes=2)
    assert one.returncode == 0, one.stderr[-3000:]
    assert two.returncode == 0, two.stderr[-3000:]
    assert "on 2 process(es)" in two.stdout and two.stdout.count("Held-out rewards char_credit ") == 1  # the main process talks

    rows = {name: [json.loads(line) for line in (tmp_path / name / "metrics.jsonl").read_text().splitlines()] for name in ("one", "two")}
    assert len(rows["two"]) == STEPS  # one row per step, not one per process
    for a, b in zip(rows["one"], rows["two"]):
        assert a["completions_sampled"] == b["completions_sampled"] == a["step"] * 16  # both processes' completions counted
        assert a["num_tokens"] == b["num_tokens"] and a["reward"] == b["reward"] and a["reward_std"] > 0  # rewards gathered whole
        assert a["loss"] == pytest.approx(b["loss"], abs=1e-7)
        assert a["grad_norm"] == pytest.approx(b["grad_norm"], rel=1e-5) and a["grad_norm"] > 0
        assert a["entropy"] == pytest.approx(b["entropy"], rel=1e-5)

    start = load_file(tiny_model_dir / "model.safetensors")
    params = {name: load_file(tmp_path / name / "final" / "model.safetensors") for name in ("one", "two")}
    assert max(float((params["one"][k] - start[k]).abs().max()) for k in start) > 1e-4  # the runs did learn something
    assert max(float((params["one"][k] - params["two"][k]).abs().max()) for k in start) < 1e-6
    logged = (tmp_path / "two" / "completions.jsonl").read_text().splitlines()
    assert len(logged) == 2 * 8  # steps 1 and 2, num_completions_to_log each, written once


def test_a_reward_error_on_one_process_stops_both(tiny_model_dir, sevens_jsonl, tmp_path):
    plugin = write(tmp_path / "rank_reward.py", (
        "import os\n"
        "def fails_on_rank_1(completions, **kwargs):\n"
        "    if os.environ.get('RANK') == '1':\n"
        "        raise RuntimeError('rank 1 is broken')\n"
        "    return [0.0 for _ in completions]\n"))
    done = run_cli(tiny_model_dir, sevens_jsonl, tmp_path / "out", "--reward_funcs", f"{plugin}:fails_on_rank_1", processes=2)
    assert done.returncode != 0
    assert "rank 1 is broken" in done.stderr and "failed on another process" in done.stderr
    assert not (tmp_path / "out" / "final").exists()


def test_prompts_must_split_over_the_processes(tiny_model_dir, sevens_jsonl, tmp_path):
    done = run_cli(tiny_model_dir, sevens_jsonl, tmp_path / "out", "--prompts_per_step", "3", processes=2)
    assert done.returncode != 0
    assert "prompts_per_step: 3 prompts do not split evenly into 2 processes x 1 accumulation steps; make it a multiple of 2" in done.stderr
    # Each process says it in one line; the only traceback is torchrun's own report that its children failed.
    assert done.stderr.count("grpo-lm train: error: prompts_per_step") == 2 and "grpo_lm/" not in done.stderr


def test_two_process_resume_continues_the_same_run(tiny_model_dir, sevens_jsonl, tmp_path):
    # A learning rate that does not depend on max_steps (TRL's default linear decay does), so the 2-step run that is resumed
    # to 3 trains its first 2 steps as the 3-step straight run does.
    constant = ("--lr_scheduler_type", "constant_with_warmup")
    straight = run_cli(tiny_model_dir, sevens_jsonl, tmp_path / "straight", "--max_steps", "3", *constant, processes=2)
    assert straight.returncode == 0, straight.stderr[-3000:]
    # Finished at step 2 with checkpoints at steps 1 and 2 (the main process writes them), then continued to step 3.
    first = run_cli(tiny_model_dir, sevens_jsonl, tmp_path / "resumed", "--max_steps", "2", "--save_steps", "1", *constant, processes=2)
    assert first.returncode == 0, first.stderr[-3000:]
    assert sorted(p.name for p in (tmp_path / "resumed").glob("checkpoint-*")) == ["checkpoint-1", "checkpoint-2"]
    again = run_cli(tiny_model_dir, sevens_jsonl, tmp_path / "resumed", "--max_steps", "3", "--resume", *constant, processes=2)
    assert again.returncode == 0, again.stderr[-3000:]
    assert again.stdout.count("checkpoint-2: continuing from step 2 to step 3") == 1  # resumed there, said once
    a, b = (load_file(tmp_path / name / "final" / "model.safetensors") for name in ("straight", "resumed"))
    assert max(float((a[k] - b[k]).abs().max()) for k in a) < 1e-6
    rows = [json.loads(line) for line in (tmp_path / "resumed" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2, 3]


def test_a_callback_that_stops_on_one_process_stops_both_after_the_same_step(tiny_model_dir, sevens_jsonl, tmp_path):
    # Only rank 1's callback asks to stop, at step 2 of 4: the flag is agreed between the processes, so both end after step 2,
    # save it as a last step and write final/; a process that went on alone would hang in the next step's collectives.
    out = tmp_path / "run"
    script = write(tmp_path / "stop_on_rank_1.py", (
        "import json, os, sys\n"
        "from transformers import TrainerCallback\n"
        "from grpo_lm import GRPOConfig, GRPOTrainer\n"
        "class StopOnRank1(TrainerCallback):\n"
        "    def on_step_end(self, args, state, control, **kwargs):\n"
        "        if os.environ['RANK'] == '1' and state.global_step == 2:\n"
        "            control.should_training_stop = True\n"
        "class Saves(TrainerCallback):\n"
        "    def on_save(self, args, state, control, **kwargs):\n"
        "        print(f\"rank {os.environ['RANK']} saved step {state.global_step}\")\n"
        "def zero(completions, **kwargs):\n"
        "    return [0.0] * len(completions)\n"
        f"args = GRPOConfig(output_dir={str(out)!r}, dataset_name={str(sevens_jsonl)!r}, max_steps=4, save_steps=1,\n"
        "                  prompts_per_step=4, num_generations=4, max_completion_length=4, eval_strategy='no', num_eval_prompts=4,\n"
        "                  logging_steps=1, report_to='none', use_cpu=True)\n"
        f"trainer = GRPOTrainer(model={str(tiny_model_dir)!r}, reward_funcs=[zero], args=args, callbacks=[StopOnRank1, Saves])\n"
        "trainer.train()  # the summary is the main process's; every process has its state\n"
        "print(f\"rank {os.environ['RANK']} stopped after step {trainer.state.global_step}\")\n"))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(Path(__file__).parent.parent)}
    done = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", str(script)],
                          capture_output=True, text=True, timeout=300, env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    for rank in (0, 1):
        assert f"rank {rank} stopped after step 2" in done.stdout
        assert f"rank {rank} saved step 2" in done.stdout and f"rank {rank} saved step 3" not in done.stdout
    assert sorted(p.name for p in out.glob("checkpoint-*")) == ["checkpoint-1", "checkpoint-2"] and (out / "final").is_dir()
    assert [json.loads(line)["step"] for line in (out / "metrics.jsonl").read_text().splitlines()] == [1, 2]
    assert json.loads((out / "summary.json").read_text())["stopped_early"] is True
