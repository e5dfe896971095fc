"""Multi-process launches form one process group with the default device, or stop with one line before writing anything.

Each test launches the way a user does: the console script or ``-m grpo_lm.cli`` under torchrun
(``python -m torch.distributed.run`` is ``torchrun``), and ``accelerate launch``, on this machine's
CPU processes without ``--device``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from support import OLD_DEFAULTS, free_port, quiet

from grpo_lm.config import GRPOConfig
from grpo_lm.errors import ConfigError
from grpo_lm.lm.trainer import GRPOTrainer

GRPO_LM = str(Path(sys.executable).with_name("grpo-lm"))
TORCHRUN = [sys.executable, "-m", "torch.distributed.run"]
ACCELERATE = str(Path(sys.executable).with_name("accelerate"))
SMALL = ["--prompts_per_step", "4", "--num_generations", "4", "--max_steps", "2", "--max_completion_length", "4",
         "--num_eval_prompts", "4", "--eval_strategy", "no", "--save_steps", "0", "--logging_steps", "1"]
# --num_eval_prompts evaluates before the first step and after the last; --logging_steps 1 (TRL's default is 10) writes a
# metrics row every step, which assert_one_group counts.


def launch(cmd: list[str], cwd: Path, **env: str) -> subprocess.CompletedProcess:
    # PET_MASTER_PORT is torchrun's --master_port: a free one, so that concurrent test runs on this machine do not meet.
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(Path(__file__).parent.parent), "PET_MASTER_PORT": free_port(), **env}
    return subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env, cwd=cwd)


def assert_one_group(done: subprocess.CompletedProcess, out: Path, steps: int) -> None:
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.count("on 2 process(es)") == 1 and "on 1 process(es)" not in done.stdout
    assert done.stdout.count("Held-out accuracy: initial") == 1  # one run, one final line
    assert [json.loads(line)["step"] for line in (out / "metrics.jsonl").read_text().splitlines()] == list(range(1, steps + 1))


@pytest.mark.slow  # the default preset's built-in model is warm-started first: about 90 s on two cores
def test_the_split_launch_of_issue_18_forms_one_group(tmp_path):
    # The launch that once split into two single-process runs writing into one directory: verbatim, default device.
    done = launch([*TORCHRUN, "--nproc_per_node", "2", GRPO_LM, "train", "--output_dir", "D", "--max_steps", "4"], cwd=tmp_path)
    assert_one_group(done, tmp_path / "D", steps=4)


@pytest.mark.parametrize("how", ["console script under torchrun", "module under torchrun", "accelerate launch --multi_gpu"])
def test_every_launcher_forms_one_group(how, tiny_model_dir, sevens_jsonl, tmp_path):
    launcher = {"console script under torchrun": [*TORCHRUN, "--nproc_per_node", "2", GRPO_LM],
                "module under torchrun": [*TORCHRUN, "--nproc_per_node", "2", "-m", "grpo_lm.cli"],
                "accelerate launch --multi_gpu": [ACCELERATE, "launch", "--multi_gpu", "--num_processes", "2", "--main_process_port",
                                                  free_port(), GRPO_LM]}[how]
    done = launch([*launcher, "train", "--model_name_or_path", str(tiny_model_dir), "--dataset_name", str(sevens_jsonl), *SMALL,
                   "--output_dir", "out"], cwd=tmp_path)
    assert_one_group(done, tmp_path / "out", steps=2)


def test_accelerate_starting_one_process_of_several_is_refused(tiny_model_dir, sevens_jsonl, tmp_path):
    # Without GPUs and without --multi_gpu, accelerate's launcher starts one process however many are asked.
    done = launch([ACCELERATE, "launch", "--num_processes", "2", "--main_process_port", free_port(), GRPO_LM, "train",
                   "--model_name_or_path", str(tiny_model_dir), "--dataset_name", str(sevens_jsonl), *SMALL, "--output_dir", "out"],
                  cwd=tmp_path)
    assert done.returncode != 0
    assert "grpo-lm train: error: --num_processes: accelerate launch started 1 process, not the several asked" in done.stderr
    assert "add --multi_gpu" in done.stderr and not (tmp_path / "out").exists()


@pytest.mark.parametrize("command", ["classic", "eval"])
def test_single_process_commands_refuse_a_multi_process_launch(command, tiny_model_dir, tmp_path):
    args = ["--output_dir", "out"] if command == "classic" else ["--model_name_or_path", str(tiny_model_dir), "--output_json", "out/eval.json"]
    done = launch([*TORCHRUN, "--nproc_per_node", "2", GRPO_LM, command, *args], cwd=tmp_path)
    assert done.returncode != 0
    line = f"grpo-lm {command}: error: WORLD_SIZE: grpo-lm {command} runs in one process, but the launcher started 2; "
    # Each process says it in one line, no traceback of ours (torchrun stops the other once one has failed, so it may not get to).
    assert line in done.stderr and "grpo_lm/" not in done.stderr
    assert "exitcode  : 2" in done.stderr and not (tmp_path / "out").exists()


def test_a_group_that_cannot_form_is_one_line(tiny_model_dir, sevens_jsonl, tmp_path):
    # WORLD_SIZE without a launcher: no rendezvous to join.
    done = launch([GRPO_LM, "train", "--model_name_or_path", str(tiny_model_dir), "--dataset_name", str(sevens_jsonl), *SMALL,
                   "--output_dir", "out"], cwd=tmp_path, WORLD_SIZE="2")
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert done.stderr.startswith("grpo-lm train: error: WORLD_SIZE: 2 processes were launched but the process group did not form (")
    assert not (tmp_path / "out").exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_device_cuda_without_a_gpu_is_one_line(tiny_model_dir, sevens_jsonl, tmp_path):
    cfg = GRPOConfig(**{**OLD_DEFAULTS, **dict(
            model_name_or_path=str(tiny_model_dir), dataset_name=str(sevens_jsonl), device="cuda", output_dir=str(tmp_path / "out"))})
    with pytest.raises(ConfigError, match="^device: cuda, but torch sees no CUDA GPU on this machine; set device auto or cpu$"):
        GRPOTrainer(args=cfg, log=quiet)
    assert not (tmp_path / "out").exists()
