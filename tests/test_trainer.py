"""The LM trainer end to end on tiny local models: it learns, writes its contract, resumes exactly, stops cleanly on a signal."""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from support import OLD_DEFAULTS, crash_at_step_3_then_resume, old_default_flags, quiet, wait_until
from transformers import AutoModelForCausalLM

from grpo_lm.checkpoints import list_checkpoints, load_trainer_state
from grpo_lm.cli import main
from grpo_lm.config import GRPOConfig
from grpo_lm.lm.trainer import GRPOTrainer
from reward_fns.registry import REWARD_FUNCS, register

if "test_sevens" not in REWARD_FUNCS:

    @register("test_sevens")
    def sevens(prompts, completions, completion_ids=None, **kwargs):
        """Fraction of the completion's characters that are '7' (0 for an empty one)."""
        return [c.count("7") / len(c) if c else 0.0 for c in completions]


def small_config(model_dir, data, out, **overrides):
    base = {**OLD_DEFAULTS, **dict(model_name_or_path=str(model_dir), dataset_name=str(data), output_dir=str(out), reward_funcs=["test_sevens"],
                num_generations=4, prompts_per_step=4, max_completion_length=4, max_steps=4, num_eval_prompts=8,
                eval_strategy="steps", eval_steps=2, save_steps=2, log_completions_steps=2, learning_rate=3e-3, warmup_steps=0, seed=0)}
    base.update(overrides)
    return GRPOConfig(**base)


def test_reward_rises_so_the_loss_has_the_right_sign(tiny_model_dir, sevens_jsonl, tmp_path):
    cfg = small_config(tiny_model_dir, sevens_jsonl, tmp_path / "run", max_steps=40, prompts_per_step=8, eval_strategy="no",
                       save_steps=0, lr_scheduler_type="constant")
    GRPOTrainer(args=cfg, log=quiet).train()
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    first, last = sum(r["reward"] for r in rows[:5]) / 5, sum(r["reward"] for r in rows[-5:]) / 5
    assert first < 0.1  # a random model rarely writes a 7 (1 token in ~98)
    assert last > first + 0.3, (first, last)


def test_outputs_contract(tiny_model_dir, sevens_jsonl, tmp_path):
    out = tmp_path / "run"
    summary = GRPOTrainer(args=small_config(tiny_model_dir, sevens_jsonl, out), log=quiet).train()
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2, 3, 4]
    for key in ("reward", "reward_std", "rewards/test_sevens/mean", "rewards/test_sevens/std", "frac_reward_zero_std",
                "completions/mean_length", "completions/clipped_ratio", "entropy", "clip_ratio/low_mean",
                "clip_ratio/high_mean", "clip_ratio/region_mean", "approx_kl", "step_time", "num_tokens", "loss",
                "grad_norm", "learning_rate", "accuracy", "completions_sampled"):
        assert key in rows[0], key
    assert "eval/accuracy" in rows[1] and "eval/accuracy" not in rows[0]
    assert rows[-1]["completions_sampled"] == 4 * 4 * 4
    assert "kl" not in rows[0]  # beta = 0: no reference model, no KL
    assert set(summary) >= {"initial_eval", "final_eval", "steps", "completions_sampled", "wall_seconds"}
    assert set(summary["final_eval"]) == {"accuracy", "reward_mean", "rewards/test_sevens/mean"}
    assert json.loads((out / "summary.json").read_text())["steps"] == 4
    AutoModelForCausalLM.from_pretrained(out / "final")
    assert (out / "training_curves.png").stat().st_size > 1000
    logged = [json.loads(line) for line in (out / "completions.jsonl").read_text().splitlines()]
    assert {"prompt", "completion", "reward", "advantage"} <= set(logged[0])
    assert sorted(p.name for p in out.glob("checkpoint-*")) == ["checkpoint-2", "checkpoint-4"]  # the last step too, to train further


def test_existing_run_is_refused_unless_resume_or_overwrite(tiny_model_dir, sevens_jsonl, tmp_path, capsys):
    out = tmp_path / "run"
    GRPOTrainer(args=small_config(tiny_model_dir, sevens_jsonl, out, max_steps=1), log=quiet).train()
    before = (out / "metrics.jsonl").read_text()
    args = ["train", "--model_name_or_path", str(tiny_model_dir), "--dataset_name", str(sevens_jsonl), "--output_dir", str(out)]
    assert main(args) == 2
    assert "already holds a run; pass --resume to continue it or --overwrite" in capsys.readouterr().err
    assert (out / "metrics.jsonl").read_text() == before


def test_killed_run_resumes_to_the_same_result(tiny_model_dir, sevens_jsonl, tmp_path):
    # Reference: six uninterrupted steps.
    ref = small_config(tiny_model_dir, sevens_jsonl, tmp_path / "ref", max_steps=6, reward_funcs=["test_sevens"])
    GRPOTrainer(args=ref, log=quiet).train()
    # Same run, but it dies at step 3 (after checkpoint-2), then is resumed.
    out = tmp_path / "resumed"
    crash_at_step_3_then_resume(small_config(tiny_model_dir, sevens_jsonl, out, max_steps=6,
                                             reward_funcs=["test_sevens", "test_crash_at_step_3"], reward_weights=[1.0, 0.0]))
    a = [json.loads(line) for line in (tmp_path / "ref" / "metrics.jsonl").read_text().splitlines()]
    b = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in b] == [1, 2, 3, 4, 5, 6]
    for ra, rb in zip(a, b):
        for key in ("reward", "loss", "entropy", "completions/mean_length"):
            assert ra[key] == pytest.approx(rb[key], abs=1e-6), (ra["step"], key)
    wa = AutoModelForCausalLM.from_pretrained(tmp_path / "ref" / "final").state_dict()
    wb = AutoModelForCausalLM.from_pretrained(out / "final").state_dict()
    assert all(torch.allclose(wa[k], wb[k], atol=1e-6) for k in wa)


def test_same_seed_same_run_and_kl_and_off_policy_paths(tiny_model_dir, sevens_jsonl, tmp_path):
    kw = dict(max_steps=2, beta=0.04, num_iterations=2, micro_batch_size=3, loss_type="dapo", epsilon_high=0.28, save_steps=0)
    runs = []
    for name in ("a", "b"):
        GRPOTrainer(args=small_config(tiny_model_dir, sevens_jsonl, tmp_path / name, **kw), log=quiet).train()
        runs.append([json.loads(line) for line in (tmp_path / name / "metrics.jsonl").read_text().splitlines()])
    def measured(rows: list[dict]) -> list[dict]:  # what the machine measures (time, memory) may differ run to run
        return [{k: v for k, v in r.items() if k != "step_time" and not k.startswith("memory/")} for r in rows]

    assert measured(runs[0]) == measured(runs[1])
    assert runs[0][0]["kl"] >= 0 and runs[0][1]["kl"] > 0  # the policy moved away from the reference
    assert runs[0][0]["approx_kl"] == 0 and runs[0][1]["approx_kl"] > 0  # max_steps 2 is one round's two passes: the second is off-policy


def test_builtin_tiny_is_warm_started_once_then_cached(tmp_path, capsys):
    args = ["eval", "--task", "addition", "--warmstart_max_steps", "20", "--num_eval_prompts", "20"]
    assert main(args) == 0
    first = capsys.readouterr()
    assert "Preparing the built-in tiny model" in first.err and "warm start step 20" in first.err
    result = json.loads(first.out)
    assert result["num_prompts"] == 20 and 0 <= result["accuracy"] <= 1
    assert main(args) == 0
    again = capsys.readouterr().err
    assert "warm start step" not in again and "Preparing the built-in tiny model" not in again  # cached: nothing is built
    assert main([*args, "--warmstart_learning_rate", "3e-4"]) == 0  # another recipe is another cache entry, built anew
    assert "Preparing the built-in tiny model" in capsys.readouterr().err
    built = [json.loads(p.read_text()) for p in (Path(os.environ["GRPO_LM_CACHE"]) / "builtin-tiny").glob("*/warmstart.json")]
    assert sorted(r["learning_rate"] for r in built if r["max_steps"] == 20) == [3e-4, 1e-3]


def test_generate_prints_prompt_and_completion(tiny_model_dir, capsys):
    assert main(["generate", "--model_name_or_path", str(tiny_model_dir), "--prompts", "1+1=,2+2=", "--max_completion_length", "3"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 2 and lines[0].startswith("1+1=") and lines[1].startswith("2+2=")


# ------------------------------------------------------ signals and kills, in a real process ----
PACED_REWARD = '''
import os
import time


def paced_length(completions, **kwargs):
    """-|len - 2| / 4, after GRPO_TEST_PACE seconds: slow enough that a test can signal the run mid-step."""
    time.sleep(float(os.environ.get("GRPO_TEST_PACE", "0")))
    return [-abs(len(c) - 2) / 4 for c in completions]
'''


def paced_args(model_dir, data, plugin, out):
    """Six steps, checkpoints every 2, rewards that vary within groups so every update moves the weights."""
    return ["train", *old_default_flags(), "--model_name_or_path", str(model_dir), "--dataset_name", str(data), "--output_dir", str(out),
            "--reward_funcs", f"{plugin}:paced_length", "--eval_strategy", "steps", "--num_generations", "4", "--prompts_per_step", "4",
            "--max_completion_length", "4", "--max_steps", "6", "--num_eval_prompts", "4", "--eval_steps", "3", "--save_steps", "2",
            "--learning_rate", "3e-3", "--warmup_steps", "0", "--log_completions_steps", "0"]


@pytest.fixture(scope="module")
def paced(tiny_model_dir, sevens_jsonl, tmp_path_factory):
    """The paced reward plug-in and the same run left alone, to compare interrupted-and-resumed runs with."""
    root = tmp_path_factory.mktemp("paced")
    plugin = root / "paced.py"
    plugin.write_text(PACED_REWARD)
    assert main(paced_args(tiny_model_dir, sevens_jsonl, plugin, root / "reference")) == 0
    return plugin, root / "reference"


def start_run(args, tmp_path):
    """``grpo-lm train`` in a child process, as a user runs it, with this process's thread count (same float results)."""
    env = {**os.environ, "OMP_NUM_THREADS": str(torch.get_num_threads()), "GRPO_TEST_PACE": "0.25"}
    log = (tmp_path / "child.log").open("w")
    return subprocess.Popen([sys.executable, "-m", "grpo_lm.cli", *args], stdout=log, stderr=subprocess.STDOUT,
                            env=env, cwd=tmp_path), tmp_path / "child.log"


def assert_same_run(reference, out):
    """Same metrics.jsonl values (all but what the machine measures: step_time, memory/peak_mb) and the same final weights, within float tolerance."""
    a = [json.loads(line) for line in (reference / "metrics.jsonl").read_text().splitlines()]
    b = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in b] == [r["step"] for r in a] == [1, 2, 3, 4, 5, 6]
    for ra, rb in zip(a, b):
        assert ra.keys() == rb.keys()
        for key in ra.keys() - {"step_time", "memory/peak_mb"}:
            assert (ra[key] is None and rb[key] is None) or ra[key] == pytest.approx(rb[key], rel=1e-5, abs=1e-6), (ra["step"], key)
    wa = AutoModelForCausalLM.from_pretrained(reference / "final").state_dict()
    wb = AutoModelForCausalLM.from_pretrained(out / "final").state_dict()
    assert all(torch.allclose(wa[k], wb[k], atol=1e-6) for k in wa)


@pytest.mark.parametrize("signum, status", [pytest.param(signal.SIGINT, 130, id="SIGINT"), pytest.param(signal.SIGTERM, 143, id="SIGTERM")])
def test_signal_saves_a_checkpoint_and_exits_cleanly(signum, status, paced, tiny_model_dir, sevens_jsonl, tmp_path):
    plugin, reference = paced
    out = tmp_path / "run"
    args = paced_args(tiny_model_dir, sevens_jsonl, plugin, out)
    proc, log = start_run(args, tmp_path)
    wait_until(lambda: (out / "metrics.jsonl").is_file() and (out / "metrics.jsonl").read_text().count("\n") >= 1, proc, log)
    proc.send_signal(signum)
    assert proc.wait(timeout=120) == status, log.read_text()
    checkpoints = list_checkpoints(out)
    step = load_trainer_state(checkpoints[-1])["step"]
    assert checkpoints[-1].name == f"checkpoint-{step}" and 1 <= step < 6  # at the boundary of the step in flight
    assert not (out / "final").exists()
    AutoModelForCausalLM.from_pretrained(checkpoints[-1] / "model")
    name = signal.Signals(signum).name
    assert log.read_text().strip().splitlines()[-1] == (
        f"grpo-lm train: stopped by {name} after step {step}; checkpoint saved to {checkpoints[-1]}, continue with --resume")
    assert "Traceback" not in log.read_text()
    assert main([*args, "--resume"]) == 0
    assert_same_run(reference, out)


def test_sigkill_mid_run_then_resume_matches_the_uninterrupted_run(paced, tiny_model_dir, sevens_jsonl, tmp_path):
    plugin, reference = paced
    out = tmp_path / "run"
    args = paced_args(tiny_model_dir, sevens_jsonl, plugin, out)
    proc, log = start_run(args, tmp_path)
    wait_until(lambda: bool(list_checkpoints(out)), proc, log)
    proc.kill()  # SIGKILL: no handler runs, nothing is flushed or saved
    assert proc.wait(timeout=60) == -signal.SIGKILL
    assert not (out / "summary.json").exists() and list_checkpoints(out)[-1].name == "checkpoint-2"
    assert main([*args, "--resume"]) == 0
    assert_same_run(reference, out)
