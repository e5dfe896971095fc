"""FSDP2 (fully_shard) on 2 CPU processes (torchrun, gloo): the update of 1 process, whole final weights, exact resume from DCP shards."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import psutil
import pytest
import torch
from support import OLD_DEFAULTS, free_port, quiet, wait_until, write
from transformers import AutoModelForCausalLM

from grpo_lm.checkpoints import list_checkpoints
from grpo_lm.config import GRPOConfig
from grpo_lm.errors import ConfigError
from grpo_lm.lm.trainer import GRPOTrainer

GRPO_LM = str(Path(sys.executable).with_name("grpo-lm"))
ACCELERATE = str(Path(sys.executable).with_name("accelerate"))
REWARD = '''
import os
import time


def dense(completions, **kwargs):
    """A reward that varies within every group (so every update moves the weights), after GRPO_TEST_PACE seconds."""
    time.sleep(float(os.environ.get("GRPO_TEST_PACE", "0")))
    return [sum(map(ord, c)) % 7 / 7 for c in completions]
'''


def train_args(model_dir: Path, data: Path, plugin: Path, out: Path, *extra: str) -> list[str]:
    return ["train", "--model_name_or_path", str(model_dir), "--dataset_name", str(data), "--reward_funcs", f"{plugin}:dense",
            "--prompts_per_step", "4", "--num_generations", "4", "--max_completion_length", "4", "--learning_rate", "1e-3",
            "--warmup_steps", "0", "--eval_strategy", "no", "--num_eval_prompts", "4", "--save_steps", "0", "--log_completions_steps", "0",
            "--logging_steps", "1", "--output_dir", str(out), *extra]  # a metrics row every step (TRL's default is 10)


def launch(args: list[str], processes: int, cwd: Path, background: bool = False, **env: str) -> subprocess.CompletedProcess | subprocess.Popen:
    """``grpo-lm`` as a user runs it: alone, or under torchrun on ``processes`` CPU processes (default device)."""
    launcher = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={processes}"] if processes > 1 else []
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(Path(__file__).parent.parent), **env}
    if background:
        log = (cwd / "child.log").open("w")
        return subprocess.Popen([*launcher, GRPO_LM, *args], stdout=log, stderr=subprocess.STDOUT, env=env, cwd=cwd)
    return subprocess.run([*launcher, GRPO_LM, *args], capture_output=True, text=True, timeout=600, env=env, cwd=cwd)


def rows(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def plugin(tmp_path_factory) -> Path:
    return write(tmp_path_factory.mktemp("fsdp") / "dense.py", REWARD)


# The refusals once made under a sharded engine are exercised: accumulation, micro-batches, chunked log-probs, and a KL
# reference (sharded too). 2 processes x 2 accumulation steps and 1 process x 4 cut each step into the same 4 shards.
SHARDED = ["--max_steps", "3", "--micro_batch_size", "2", "--logprob_chunk_size", "2", "--beta", "0.04", "--fsdp", "full_shard",
           "--gradient_accumulation_steps", "2"]


@pytest.fixture(scope="module")
def runs(plugin, tiny_model_dir, sevens_jsonl, tmp_path_factory) -> Path:
    """The same 3 steps on 1 unsharded process and on 2 sharded ones (the straight run the kill-and-resume test compares with)."""
    root = tmp_path_factory.mktemp("runs")
    unsharded = [a for a in SHARDED if a not in ("--fsdp", "full_shard")]
    unsharded[unsharded.index("--gradient_accumulation_steps") + 1] = "4"
    one = launch(train_args(tiny_model_dir, sevens_jsonl, plugin, root / "one", *unsharded, "--log_completions_steps", "1",
                            "--fast_decoder", "false"), 1, root)  # fsdp runs the model's own forward; so does the reference
    assert one.returncode == 0, one.stderr[-3000:]
    two = launch(train_args(tiny_model_dir, sevens_jsonl, plugin, root / "two", *SHARDED, "--log_completions_steps", "1"), 2, root)
    assert two.returncode == 0, two.stderr[-3000:]
    assert "on 2 process(es)" in two.stdout and "forward: the model's own (fsdp" in two.stdout
    return root


def test_two_sharded_processes_make_the_update_of_one(runs, tiny_model_dir):
    a, b = rows(runs / "one"), rows(runs / "two")
    assert [r["step"] for r in b] == [1, 2, 3]
    for ra, rb in zip(a, b):
        assert ra["reward"] == rb["reward"] and ra["reward_std"] > 0 and ra["num_tokens"] == rb["num_tokens"]  # the same samples
        for key in ("loss", "grad_norm", "entropy", "kl", "approx_kl"):
            assert ra[key] == pytest.approx(rb[key], rel=1e-5, abs=1e-7), (ra["step"], key)
    # Sampling under sharding drew the same completions as the unsharded run. Each logs its first completions of each group
    # (the main process its own shards): 2 of each of 4 groups alone, 4 of each of its 2 groups sharded.
    logged = {name: [json.loads(line)["completion"] for line in (runs / name / "completions.jsonl").read_text().splitlines()[:8]]
              for name in ("one", "two")}
    assert logged["one"][:4] == logged["two"][0:2] + logged["two"][4:6]
    # final/ is one whole checkpoint that from_pretrained loads: the same weights, and the same files, as the unsharded run's.
    start = AutoModelForCausalLM.from_pretrained(tiny_model_dir).state_dict()
    wa, wb = (AutoModelForCausalLM.from_pretrained(runs / name / "final").state_dict() for name in ("one", "two"))
    assert max(float((wa[k] - start[k]).abs().max()) for k in wa) > 1e-4  # the runs learned something
    assert max(float((wa[k] - wb[k]).abs().max()) for k in wa) < 1e-5
    assert sorted(p.name for p in (runs / "two" / "final").iterdir()) == sorted(p.name for p in (runs / "one" / "final").iterdir())
    assert json.loads((runs / "two" / "final" / "config.json").read_text())["architectures"] == ["LlamaForCausalLM"]


def test_sigkill_then_resume_from_sharded_checkpoints_matches_the_straight_run(runs, plugin, tiny_model_dir, sevens_jsonl, tmp_path):
    out = tmp_path / "run"
    resumable = train_args(tiny_model_dir, sevens_jsonl, plugin, out, *SHARDED, "--log_completions_steps", "1", "--save_steps", "1")
    proc = launch(resumable, 2, tmp_path, background=True, GRPO_TEST_PACE="0.5")
    wait_until(lambda: bool(list_checkpoints(out)), proc, tmp_path / "child.log", timeout=300)
    # SIGKILL to both workers and torchrun (whose workers have sessions of their own): no handler runs, nothing is flushed or saved.
    workers = psutil.Process(proc.pid).children(recursive=True)
    for p in [*workers, psutil.Process(proc.pid)]:
        p.kill()
    psutil.wait_procs(workers, timeout=60)
    proc.wait(timeout=60)
    assert not (out / "final").exists()
    last = list_checkpoints(out)[-1]
    assert last.name in ("checkpoint-1", "checkpoint-2")  # killed mid-run
    # Each process wrote its own shard of the weights and optimizer state; the main process wrote the trainer state beside them.
    assert sorted(p.name for p in (last / "sharded").iterdir()) == [".metadata", "__0_0.distcp", "__1_0.distcp"]
    assert not (last / "model").exists() and (last / "trainer_state.pt").is_file()
    again = launch([*resumable, "--resume"], 2, tmp_path)
    assert again.returncode == 0, again.stderr[-3000:]
    assert f"Resumed from {last}: continuing from step {last.name.split('-')[1]} to step 3, " in again.stdout
    a, b = rows(runs / "two"), rows(out)
    assert [r["step"] for r in b] == [1, 2, 3]
    for ra, rb in zip(a, b):
        assert ra["reward"] == rb["reward"], ra["step"]  # the same samples, step by step
        for key in ("loss", "grad_norm", "entropy", "kl"):
            assert ra[key] == pytest.approx(rb[key], rel=1e-5, abs=1e-7), (ra["step"], key)
    wa, wb = (AutoModelForCausalLM.from_pretrained(p / "final").state_dict() for p in (runs / "two", out))
    assert all(torch.allclose(wa[k], wb[k], atol=1e-6) for k in wa)


def test_accelerate_fsdp2_config_runs_the_same_sharded_path(plugin, tiny_model_dir, sevens_jsonl, tmp_path):
    # accelerate's own FSDP2 flags, on CPU processes: its state stays MULTI_CPU there, and the trainer shards with fully_shard.
    done = subprocess.run([ACCELERATE, "launch", "--num_processes", "2", "--main_process_port", free_port(), "--use_fsdp",
                           "--fsdp_version", "2", "--fsdp_cpu_ram_efficient_loading", "false", GRPO_LM,
                           *train_args(tiny_model_dir, sevens_jsonl, plugin, tmp_path / "out", "--max_steps", "1")],
                          capture_output=True, text=True, timeout=600, cwd=tmp_path,
                          env={**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(Path(__file__).parent.parent)})
    assert done.returncode == 0, done.stderr[-3000:]
    assert "on 2 process(es)" in done.stdout and "forward: the model's own (fsdp" in done.stdout
    AutoModelForCausalLM.from_pretrained(tmp_path / "out" / "final")


@pytest.mark.parametrize("value, message", [
    ("offload", "fsdp: 'offload'; give full_shard or shard_grad_op"),
    ("full_shard shard_grad_op", "fsdp: 'full_shard shard_grad_op'; give full_shard or shard_grad_op"),
    ("hybrid_shard", "hybrid sharding are not implemented"),
])
def test_fsdp_values_are_checked(value, message):
    with pytest.raises(ConfigError, match=message):
        GRPOConfig(fsdp=value)
    GRPOConfig(fsdp="full_shard auto_wrap")  # TRL's usual spelling


@pytest.mark.parametrize("env, fsdp, message", [
    ({"ACCELERATE_USE_FSDP": "true", "FSDP_VERSION": "1"}, None, "fsdp_version: 1 in the accelerate config; this trainer runs FSDP2"),
    ({"ACCELERATE_USE_FSDP": "true", "FSDP_VERSION": "2", "FSDP_OFFLOAD_PARAMS": "true"}, None,
     "fsdp_offload_params: set in the accelerate config"),
    ({"ACCELERATE_USE_FSDP": "true", "FSDP_VERSION": "2"}, "full_shard", "fsdp: also set by the accelerate config"),
    ({"ACCELERATE_USE_DEEPSPEED": "true"}, None, "distributed_type: DEEPSPEED in the accelerate config is not supported; shard with FSDP2"),
], ids=["fsdp1", "offload", "twice", "deepspeed"])
def test_refused_engine_settings_are_one_line_before_anything_is_written(env, fsdp, message, tiny_model_dir, sevens_jsonl, tmp_path,
                                                                          monkeypatch):
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    cfg = GRPOConfig(**{**OLD_DEFAULTS, **dict(
            model_name_or_path=str(tiny_model_dir), dataset_name=str(sevens_jsonl), output_dir=str(tmp_path / "out"), fsdp=fsdp)})
    with pytest.raises(ConfigError, match=message):
        GRPOTrainer(args=cfg, log=quiet)
    assert not (tmp_path / "out").exists()


def test_lora_under_fsdp_and_a_checkpoint_of_the_other_engine_are_refused(tiny_model_dir, sevens_jsonl, tmp_path):
    base = {**OLD_DEFAULTS, **dict(model_name_or_path=str(tiny_model_dir), dataset_name=str(sevens_jsonl), prompts_per_step=4, num_generations=4,
                max_completion_length=4, num_eval_prompts=4, eval_strategy="no", log_completions_steps=0)}
    with pytest.raises(ConfigError, match="^use_peft: LoRA under fsdp is not implemented"):
        GRPOTrainer(args=GRPOConfig(**base, output_dir=str(tmp_path / "lora"), fsdp="full_shard", use_peft=True), log=quiet)
    GRPOTrainer(args=GRPOConfig(**base, output_dir=str(tmp_path / "out"), max_steps=1, save_steps=1), log=quiet)._checkpoint()
    with pytest.raises(ConfigError, match="checkpoint-0 was written without fsdp; resume it with the same fsdp setting"):
        GRPOTrainer(args=GRPOConfig(**base, output_dir=str(tmp_path / "out"), max_steps=1, resume=True, fsdp="full_shard"), log=quiet)
