"""What a user meets running the console script: the run's file modes, the config saved in summary.json, a run
directory given as a model, and the classic progress bar."""

from __future__ import annotations

import json
import re
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest
from datasets import Dataset
from support import quiet

from grpo_lm.config import GRPOConfig
from grpo_lm.lm.trainer import GRPOTrainer

CLI = str(Path(sys.executable).with_name("grpo-lm"))


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory, tiny_model_dir, sevens_jsonl) -> Path:
    """A 2-step run of the console script, under umask 0o027, with its final model and checkpoints of steps 1 and 2."""
    out = tmp_path_factory.mktemp("finished") / "run"
    subprocess.run([CLI, "train", "--model_name_or_path", str(tiny_model_dir), "--dataset_name", str(sevens_jsonl), "--output_dir", str(out),
                    "--max_steps", "2", "--save_steps", "1", "--num_generations", "2", "--prompts_per_step", "2",
                    "--max_completion_length", "3", "--num_eval_prompts", "4"],
                   capture_output=True, text=True, check=True, umask=0o027)
    return out


def test_a_run_writes_its_files_by_the_umask_and_summary_json_records_the_rewards_that_ran(finished_run):
    out = finished_run
    modes = {p.name: stat.S_IMODE(p.stat().st_mode) for p in out.iterdir() if p.is_file()}
    assert {"summary.json", "metrics.jsonl", "completions.jsonl", "training_curves.png"} <= set(modes)
    assert modes == dict.fromkeys(modes, 0o640), modes  # 0o666 less the umask, summary.json too
    summary = json.loads((out / "summary.json").read_text())
    assert summary["rewards"] == summary["config"]["reward_funcs"] == ["exact_match"]  # a dataset's default reward, named in both


def test_a_callable_reward_is_recorded_by_its_name(tmp_path, tiny_model_dir):
    def digits(completions, **kwargs):
        return [float(c.isdigit()) for c in completions]

    cfg = GRPOConfig(output_dir=str(tmp_path / "run"), max_steps=1, num_generations=2, prompts_per_step=2, max_completion_length=3,
                     num_eval_prompts=4, save_steps=0)
    summary = GRPOTrainer(model=str(tiny_model_dir), reward_funcs=[digits, "exact_match"], args=cfg,
                          train_dataset=Dataset.from_list([{"prompt": f"{i}+1=", "answer": str(i + 1)} for i in range(20)]), log=quiet).train()
    assert summary["rewards"] == summary["config"]["reward_funcs"] == ["digits", "exact_match"]
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["config"]["reward_funcs"] == ["digits", "exact_match"]
    assert cfg.reward_funcs == []  # the config given is left as it was, so it can be given again with the same functions


def test_a_run_directory_given_as_the_model_names_the_model_inside_it(tmp_path, finished_run, sevens_jsonl):
    out = shutil.copytree(finished_run, tmp_path / "run")  # a copy: its final model is deleted below

    def eval_error() -> str:
        done = subprocess.run([CLI, "eval", "--model_name_or_path", str(out), "--dataset_name", str(sevens_jsonl)], capture_output=True,
                              text=True)
        assert done.returncode == 2 and len(done.stderr.splitlines()) == 1, done.stderr
        return done.stderr.strip()

    assert eval_error() == (f"grpo-lm eval: error: model_name_or_path: '{out}' is not a model directory (no config.json there); "
                            f"it is a grpo-lm run directory: use {out / 'final'}")
    shutil.rmtree(out / "final")  # a run stopped before its end has only checkpoints
    newest = max(out.glob("checkpoint-*"), key=lambda d: int(d.name.split("-")[1]))
    assert newest.name != "checkpoint-1"  # the hint names the newest of several
    assert eval_error().endswith(f"it is a grpo-lm run directory with no final model yet: use {newest / 'model'}")


def test_the_classic_progress_bar_ends_at_the_steps_taken_and_draws_its_end_once(tmp_path):
    """The last update finishes its episodes past total_timesteps: the bar's total follows, and its final state is drawn once."""
    done = subprocess.run([CLI, "classic", "--total_timesteps", "3000", "--output_dir", str(tmp_path / "run")], capture_output=True,
                          text=True, check=True)
    steps = json.loads((tmp_path / "run" / "summary.json").read_text())["env_steps"]
    assert steps > 3000  # CartPole's episodes do not end on the 3000th step, so the bar's end is tested past its first total
    frames = [f.strip() for f in re.split(r"[\r\n]", done.stderr) if "step" in f]
    counts = [tuple(map(int, m.groups())) for f in frames if (m := re.search(r"\| (\d+)/(\d+) \[", f))]
    assert len(counts) == len(frames), frames  # every frame shows n/total; past its total tqdm would draw "3006step [...]"
    assert all(total == 3000 and n < 3000 for n, total in counts[:-1]), frames
    assert counts[-1] == (steps, steps) and frames[-1].startswith("100%"), frames  # the end, drawn once
