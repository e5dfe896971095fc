"""Reward functions under limits: ``reward_timeout`` (a hung function ends the run in one line, in about its limit, and the
run resumes), the user's own frames under the line of one that raises, and TRL's keywords (the dataset's answer as it is,
the trainer's ``TrainerState``, ``log_metric`` and ``log_extra``)."""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from datasets import Dataset
from support import quiet, write
from transformers import TrainerState

from grpo_lm.cli import main
from grpo_lm.config import GRPOConfig
from grpo_lm.errors import ConfigError, RewardFunctionError
from grpo_lm.inference_config import EvalConfig
from grpo_lm.lm.scoring import RewardSet
from grpo_lm.lm.trainer import GRPOTrainer

CLI = str(Path(sys.executable).with_name("grpo-lm"))
RUN = ["--num_generations", "2", "--prompts_per_step", "2", "--max_completion_length", "3", "--logging_steps", "1"]


def api_config(out: Path, **overrides) -> GRPOConfig:
    options = dict(output_dir=str(out), num_generations=2, prompts_per_step=2, max_completion_length=3, logging_steps=1,
                   max_steps=2, save_steps=1, report_to="none")
    return GRPOConfig(**{**options, **overrides})


@pytest.fixture
def release():
    """Set at the end of the test: what a hung reward waits on, so that the threads it leaves behind end with the test."""
    event = threading.Event()
    yield event
    event.set()


@pytest.mark.parametrize("config", [GRPOConfig, EvalConfig])
def test_reward_timeout_must_not_be_negative(config):
    with pytest.raises(ConfigError, match=r"^reward_timeout: must be >= 0 seconds \(0 waits forever\), got -1.0$"):
        config(reward_timeout=-1)
    assert config().reward_timeout == 300.0


def test_a_reward_that_sleeps_forever_ends_the_console_run_in_one_line_within_the_timeout(tiny_model_dir, sevens_jsonl, tmp_path):
    """Through the console script: exit 2, the last line names the function, the step and a prompt, and from the moment the
    function hangs to the process's exit takes at most reward_timeout + 5 s (the stuck thread does not hold the exit)."""
    entered = tmp_path / "entered"
    plugin = write(tmp_path / "hang.py", (
        "import threading, time\n"
        "def hang(completions, trainer_state, **kwargs):\n"
        "    if trainer_state.global_step >= 1:\n"
        f"        open({str(entered)!r}, 'w').write(repr(time.time()))\n"
        "        threading.Event().wait()  # for ever\n"
        "    return [0.0] * len(completions)\n"))
    out = tmp_path / "run"
    done = subprocess.run([CLI, "train", "--model_name_or_path", str(tiny_model_dir), "--dataset_name", str(sevens_jsonl), "--output_dir",
                           str(out), "--reward_funcs", f"{plugin}:hang", "--reward_timeout", "2", "--max_steps", "3", "--save_steps", "1",
                           *RUN], capture_output=True, text=True, timeout=120, env={**os.environ, "OMP_NUM_THREADS": "1"})
    hung_for = time.time() - float(entered.read_text())
    assert done.returncode == 2, done.stderr
    last = done.stderr.strip().splitlines()[-1]
    assert last.startswith("grpo-lm train: error: reward_timeout: reward function 'hang' did not return within 2 s at step 2 "
                           "(4 completions, the first for prompt 'q"), done.stderr
    assert last.endswith("; make it return sooner, or raise reward_timeout (0 waits forever)")
    assert "Traceback" not in done.stderr
    assert hung_for <= 2 + 5, hung_for
    print(f"hung reward to exit: {hung_for:.2f} s; its last line: {last}")  # docs/failures.md quotes them
    assert (out / "checkpoint-1" / "trainer_state.pt").is_file() and not (out / "checkpoint-2").exists()


def test_an_async_reward_past_the_timeout_stops_the_run_and_resume_continues(tiny_model_dir, sevens_jsonl, tmp_path):
    """An async judge that never answers (awaiting for ever) is cancelled at the limit; the checkpoint before it is intact,
    and the run resumes from it once the judge answers."""
    answering = []

    async def judge(completions, trainer_state, **kwargs):
        if trainer_state.global_step >= 1 and not answering:
            await asyncio.sleep(3600)
        return [0.5] * len(completions)

    cfg = api_config(tmp_path / "run", model_name_or_path=str(tiny_model_dir), dataset_name=str(sevens_jsonl), max_steps=3,
                     reward_timeout=1)
    start = time.monotonic()
    with pytest.raises(RewardFunctionError, match=r"^reward_timeout: reward function 'judge' did not return within 1 s at step 2 "
                                                  r"\(4 completions, the first for prompt 'q\d+:'\)"):
        GRPOTrainer(reward_funcs=judge, args=cfg, log=quiet).train()
    assert time.monotonic() - start < 30  # the hour's sleep is not waited for
    assert sorted(p.name for p in (tmp_path / "run").glob("checkpoint-*")) == ["checkpoint-1"]
    answering.append(True)
    cfg.resume = True
    summary = GRPOTrainer(reward_funcs=judge, args=cfg, log=quiet).train()
    assert summary["steps"] == 3
    assert [json.loads(r)["step"] for r in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()] == [1, 2, 3]


def test_every_kind_of_hang_is_left_behind_at_the_limit_in_daemon_threads(release):
    """A sync function, a coroutine that blocks its event loop, and one stuck in asyncio.to_thread: each is named at the
    limit, and every thread left behind is a daemon, which interpreter exit does not wait for."""
    def sync_hang(completions, **kwargs):
        release.wait()

    async def blocks_the_loop(completions, **kwargs):
        release.wait()

    async def stuck_in_a_thread(completions, **kwargs):
        await asyncio.to_thread(release.wait)

    async def fine(completions, **kwargs):
        return [1.0] * len(completions)

    for hang in (sync_hang, blocks_the_loop, stuck_in_a_thread):
        rewards = RewardSet(["fine", hang.__name__], [fine, hang], [1.0, 1.0], timeout=0.3)
        start = time.monotonic()
        with pytest.raises(RewardFunctionError, match=rf"'{hang.__name__}' did not return within 0.3 s \(1 completions, the first "
                                                      r"for prompt 'p'\)"):
            rewards.score(["p"], ["c"], None, {}, TrainerState())
        assert time.monotonic() - start < 0.3 + 1.5
    left = [t for t in threading.enumerate() if t.name in ("reward function", "reward executor")]
    assert len(left) >= 3 and all(t.daemon for t in left)


def test_a_reward_model_is_under_the_same_limit(release):
    """A reward model whose forward never returns (a pre-hook waits) is named at the limit, as a function is."""
    from test_reward_models import reward_model

    from grpo_lm.lm.reward_models import reward_set
    from grpo_lm.lm.tiny_model import build_tokenizer

    model = reward_model()
    model.config._name_or_path = "org/stuck-rm"
    model.register_forward_pre_hook(lambda module, args: release.wait())
    rewards = reward_set([model], processing_classes=build_tokenizer(), timeout=0.3)
    with pytest.raises(RewardFunctionError, match=r"reward function 'stuck-rm' did not return within 0.3 s \(2 completions"):
        rewards.score(["1+1=", "2+2="], ["2", "4"], None, {}, TrainerState())


def test_a_reward_stuck_in_c_code_holding_the_gil_ends_the_process_soon_after_the_limit(tmp_path):
    # re's matcher never releases the GIL, so the waiting thread cannot run to report the timeout: faulthandler's watchdog
    # (a C thread) ends the process GIL_GRACE_S after the limit, with each thread's stack.
    script = write(tmp_path / "backtrack.py", (
        "import re\n"
        "from grpo_lm.lm.scoring import RewardSet\n"
        "def backtracks(completions, **kwargs):\n"
        "    return [float(bool(re.match(r'(a+)+$', 'a' * 40 + 'b'))) for _ in completions]\n"
        "import time\n"
        "from transformers import TrainerState\n"
        "print(time.monotonic(), flush=True)\n"
        "RewardSet.from_specs([backtracks], timeout=0.5).score(['p'], ['c'], [[1]], {}, TrainerState())\n"))
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=60,
                          env={**os.environ, "PYTHONPATH": str(Path(__file__).parent.parent)})
    elapsed = time.monotonic() - float(done.stdout.split()[0])  # from the call (CLOCK_MONOTONIC is the machine's)
    assert done.returncode == 1 and done.stderr.startswith("Timeout (0:00:04.5") and "backtrack.py" in done.stderr
    assert 4.5 <= elapsed < 0.5 + 4.0 + 1.0  # the limit, the grace, and a second


def test_timeout_zero_waits_as_long_as_the_function_takes():
    def slow(completions, **kwargs):
        time.sleep(0.3)
        return [1.0] * len(completions)

    assert RewardSet(["slow"], [slow], [1.0], timeout=0).score(["p"], ["c"], None, {}, TrainerState())[0].tolist() == [1.0]
    with pytest.raises(RewardFunctionError, match="'slow' did not return within 0.1 s"):
        RewardSet(["slow"], [slow], [1.0], timeout=0.1).score(["p"], ["c"], None, {}, TrainerState())


def test_a_raising_reward_shows_the_users_file_line_and_code_under_the_one_line(tiny_model_dir, sevens_jsonl, tmp_path, capsys):
    plugin = write(tmp_path / "judge.py", (
        "import json\n"
        "def parse(text):\n"
        "    return json.loads('{' + text + ':')['score']  # never JSON\n"
        "def judge(completions, **kwargs):\n"
        "    scores = []\n"
        "    for c in completions:\n"
        "        scores.append(parse(c))\n"
        "    return scores\n"))
    args = ["train", "--model_name_or_path", str(tiny_model_dir), "--dataset_name", str(sevens_jsonl), "--output_dir", str(tmp_path / "run"),
            "--reward_funcs", f"{plugin}:judge", "--max_steps", "1", *RUN]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    print("\n".join(err[-5:]))  # docs/failures.md quotes it
    assert err[-5].startswith("grpo-lm train: error: reward function 'judge' raised JSONDecodeError: ")
    assert err[-4:] == [f'  File "{plugin}", line 7, in judge', "    scores.append(parse(c))",
                        f'  File "{plugin}", line 3, in parse', "    return json.loads('{' + text + ':')['score']  # never JSON"]


def test_the_frames_of_an_async_reward_are_its_own_not_asyncios():
    async def rates(completions, **kwargs):
        await asyncio.sleep(0)
        return [1.0 / len(c) for c in completions]

    with pytest.raises(RewardFunctionError) as caught:
        RewardSet(["rates"], [rates], [1.0], timeout=5).score(["p", "q"], ["ab", ""], None, {}, TrainerState())
    assert str(caught.value) == ("reward function 'rates' raised ZeroDivisionError: float division by zero on sample 1 (prompt 'q', "
                                 "completion '')")
    line = rates.__code__.co_firstlineno + 2
    assert caught.value.frames == [f'  File "{__file__}", line {line}, in rates\n    return [1.0 / len(c) for c in completions]\n',
                                   f'  File "{__file__}", line {line}, in <listcomp>\n    return [1.0 / len(c) for c in completions]\n']


def test_a_reward_gets_the_int_answer_the_trainers_state_and_logs_a_metric_and_a_column(tiny_model_dir, tmp_path):
    rows = [{"prompt": f"q{i}:", "answer": 7 * i} for i in range(8)]
    seen = []

    def sized(completions, answer, trainer_state, log_metric, log_extra, **kwargs):
        seen.append((type(answer[0]), trainer_state, trainer_state.global_step))
        log_metric("judge/calls", 10.0 + trainer_state.global_step)
        log_metric("judge/calls", 20.0 + trainer_state.global_step)
        log_extra("judge_note", [f"len {len(c)}" for c in completions])
        return [float(len(c)) for c in completions]

    trainer = GRPOTrainer(model=str(tiny_model_dir), reward_funcs=sized, args=api_config(tmp_path / "run", eval_fraction=0.25),
                          train_dataset=Dataset.from_list(rows), log=quiet)
    trainer.train()
    assert [(kind, state is trainer.state, step) for kind, state, step in seen] == [(int, True, 0), (int, True, 1)]
    metrics = [json.loads(r) for r in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["judge/calls"] for r in metrics] == [15.0, 16.0]  # the mean of the step's two calls
    logged = [json.loads(r) for r in (tmp_path / "run" / "completions.jsonl").read_text().splitlines()]
    assert logged and all(r["judge_note"] == f"len {len(r['completion'])}" and isinstance(r["answer"], int) for r in logged)


@pytest.mark.parametrize("fn, message", [
    (lambda completions, log_extra, **kw: log_extra("note", ["x"]) or [0.0] * len(completions),
     "log_extra: column 'note' got 1 values for 2 completions; give one per completion"),
    (lambda completions, log_extra, **kw: log_extra("advantage", [0, 0]) or [0.0] * len(completions),
     "raised ValueError: log_extra: 'advantage' is not a name the completions table can take"),
    (lambda completions, log_metric, **kw: log_metric("judge", float("nan")) or [0.0] * len(completions),
     r"raised ValueError: log_metric\('judge', nan\): give a name and a finite number"),
])
def test_bad_logging_from_a_reward_is_one_line_naming_it(fn, message):
    with pytest.raises(RewardFunctionError, match=message):
        RewardSet(["fn"], [fn], [1.0]).score(["p", "q"], ["a", "b"], None, {}, TrainerState())


@pytest.mark.slow
def test_a_reward_that_hangs_on_one_process_stops_both_within_the_timeout(tiny_model_dir, sevens_jsonl, tmp_path):
    """Under torchrun (2 CPU processes): rank 1's reward never returns; rank 1 stops at the limit with the one line, rank 0
    (waiting for the step's rewards) stops with it, and the launcher ends within reward_timeout + 5 s of the hang."""
    entered = tmp_path / "entered"
    plugin = write(tmp_path / "rank_hang.py", (
        "import os, threading, time\n"
        "def hangs_on_rank_1(completions, **kwargs):\n"
        "    if os.environ.get('RANK') == '1':\n"
        f"        open({str(entered)!r}, 'w').write(repr(time.time()))\n"
        "        threading.Event().wait()\n"
        "    return [0.0] * len(completions)\n"))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m", "grpo_lm.cli", "train",
           "--model_name_or_path", str(tiny_model_dir), "--dataset_name", str(sevens_jsonl), "--output_dir", str(tmp_path / "run"),
           "--reward_funcs", f"{plugin}:hangs_on_rank_1", "--reward_timeout", "2", "--prompts_per_step", "4", "--num_generations", "2",
           "--max_completion_length", "3", "--max_steps", "2", "--device", "cpu"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(Path(__file__).parent.parent)}
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    hung_for = time.time() - float(entered.read_text())
    assert done.returncode != 0
    assert "reward_timeout: reward function 'hangs_on_rank_1' did not return within 2 s at step 1" in done.stderr, done.stderr
    assert "a reward function failed on another process; its message is above" in done.stderr
    assert hung_for <= 2 + 5, hung_for
    print(f"hung reward to the launcher's exit: {hung_for:.2f} s")
