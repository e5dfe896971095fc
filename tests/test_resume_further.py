"""Training a finished run further, and resuming past damaged checkpoints, in LM and classic mode, through the console script.

Each mode has a straight run and a shorter finished one (module fixtures); every test works on a copy of the finished one.
Continuing it must redo no step and end where the straight run ends; a damaged newest checkpoint must cost one warning
line and a fallback to the one before, from which the run again matches the straight one, step for step.

The learning rate must not depend on the run's length for that equality: LM mode's default schedule
(constant_with_warmup, 10 updates of warm-up) does not, and classic mode runs with ``--anneal_lr false``. A schedule
that does is recomputed from the new length on resume (:func:`test_a_longer_schedule_is_recomputed_on_resume`).
"""

from __future__ import annotations

import json
import os
import random
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from safetensors.torch import load_file, save_file
from support import old_default_flags, snapshot
from transformers import AutoModelForCausalLM, get_scheduler

from grpo_lm.checkpoints import list_checkpoints, load_model_weights, load_scheduler_state, load_trainer_state, resume_checkpoint
from grpo_lm.outputs import read_jsonl

GRPO_LM = Path(sys.executable).with_name("grpo-lm")
LENGTH_REWARD = '''
def near_two(completions, **kwargs):
    """-|len - 2| / 4: completions' lengths differ within a group, so every update moves the weights."""
    return [-abs(len(c) - 2) / 4 for c in completions]
'''
MEASURED = {"step_time", "memory/peak_mb", "sps", "wall_seconds"}  # what the machine measures differs run to run


def launch(*args: object) -> subprocess.CompletedProcess:
    """``grpo-lm ARGS`` as a user runs it, on one thread (so that every run computes the same floats)."""
    return subprocess.run([str(GRPO_LM), *map(str, args)], capture_output=True, text=True, timeout=600,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})


def ok(done: subprocess.CompletedProcess) -> list[str]:
    """The lines a run that must succeed printed on stdout, after checking that it did, without a traceback."""
    assert done.returncode == 0 and "Traceback" not in done.stderr, done.stdout + done.stderr[-3000:]
    return done.stdout.splitlines()


def assert_rows_match(reference: list[dict], rows: list[dict], key: str) -> None:
    """Same steps, and every metric equal to float tolerance but what the machine measures."""
    assert [r[key] for r in rows] == [r[key] for r in reference]
    for ra, rb in zip(reference, rows):
        assert ra.keys() == rb.keys()
        for name in ra.keys() - MEASURED:
            assert (ra[name] is None and rb[name] is None) or ra[name] == pytest.approx(rb[name], rel=1e-5, abs=1e-6), (ra[key], name)


def garbage(path: Path) -> None:
    """Overwrite ``path`` with as many seeded random bytes: a file that was never a checkpoint."""
    path.write_bytes(random.Random(0).randbytes(path.stat().st_size))


def truncate(path: Path, size: int = 100) -> None:
    """Cut ``path`` to its first ``size`` bytes, as a partial copy between machines leaves it."""
    path.write_bytes(path.read_bytes()[:size])


# ------------------------------------------------------------------------------------- LM mode ----
@pytest.fixture(scope="module")
def lm(tiny_model_dir, sevens_jsonl, tmp_path_factory) -> SimpleNamespace:
    """A straight 6-step run and a finished 4-step one (checkpoints every 2 steps), and the arguments that made them."""
    root = tmp_path_factory.mktemp("lm_further")
    plugin = root / "near_two.py"
    plugin.write_text(LENGTH_REWARD)

    def args(out: Path, max_steps: int) -> list[object]:
        return ["train", *old_default_flags(), "--eval_strategy", "steps",
                "--model_name_or_path", tiny_model_dir, "--dataset_name", sevens_jsonl, "--output_dir", out,
                "--reward_funcs", f"{plugin}:near_two", "--num_generations", 4, "--prompts_per_step", 4, "--max_completion_length", 4,
                "--num_eval_prompts", 8, "--eval_steps", 2, "--save_steps", 2, "--learning_rate", 3e-3, "--max_steps", max_steps]

    ok(launch(*args(root / "straight", 6)))
    ok(launch(*args(root / "finished", 4)))
    return SimpleNamespace(args=args, straight=root / "straight", finished=root / "finished")


def lm_copy(lm: SimpleNamespace, tmp_path: Path) -> Path:
    return Path(shutil.copytree(lm.finished, tmp_path / "run"))


def assert_same_weights(a: Path, b: Path) -> None:
    wa, wb = load_file(a / "model.safetensors"), load_file(b / "model.safetensors")
    assert wa.keys() == wb.keys() and all(torch.allclose(wa[k], wb[k], atol=1e-6) for k in wa)


def test_a_finished_lm_run_continues_to_a_larger_max_steps_without_redoing_a_step(lm, tmp_path):
    out = lm_copy(lm, tmp_path)
    assert [p.name for p in list_checkpoints(out)] == ["checkpoint-2", "checkpoint-4"]  # the last step is kept
    before = (out / "metrics.jsonl").read_text()
    first_summary = json.loads((out / "summary.json").read_text())
    lines = ok(launch(*lm.args(out, 6), "--resume"))
    assert f"Resumed from {out}/checkpoint-4: continuing from step 4 to step 6, 4 prompts x 4 completions on 1 process(es) -> {out}" in lines
    assert not any(line.startswith("Initial held-out") for line in lines)  # not measured again ...
    summary = json.loads((out / "summary.json").read_text())
    assert summary["initial_eval"] == first_summary["initial_eval"]  # ... but the run's own, from the checkpoint, is compared with
    # A reward of the user's own leads the last line; the accuracy after it starts from the run's own initial figure.
    assert lines[-1].startswith("Held-out rewards near_two ")
    assert f"accuracy (exact match) {first_summary['initial_eval']['accuracy']:.3f} -> " in lines[-1]
    assert (out / "metrics.jsonl").read_text().startswith(before)  # rows for the new steps only, after the old ones as they were
    assert_rows_match(read_jsonl(lm.straight / "metrics.jsonl"), read_jsonl(out / "metrics.jsonl"), "step")
    assert_same_weights(lm.straight / "final", out / "final")
    assert summary["steps"] == 6 and [p.name for p in list_checkpoints(out)] == ["checkpoint-4", "checkpoint-6"]

    # The same max_steps again: one line, exit 0, nothing touched.
    files = snapshot(out)
    lines = ok(launch(*lm.args(out, 6), "--resume"))
    assert lines[-1] == (f"Nothing to do: {out}/checkpoint-6 is the end of the run (step 6, max_steps 6); raise max_steps or "
                         "max_completions to train it further")
    assert snapshot(out) == files


def test_a_run_stopped_before_its_final_outputs_writes_them_on_resume(lm, tmp_path):
    out = lm_copy(lm, tmp_path)
    (out / "summary.json").unlink()
    shutil.rmtree(out / "final")  # as if the run died after saving its last checkpoint
    before = (out / "metrics.jsonl").read_text()
    lines = ok(launch(*lm.args(out, 4), "--resume"))
    assert f"Resumed from {out}/checkpoint-4: continuing from step 4 to step 4, 4 prompts x 4 completions on 1 process(es) -> {out}" in lines
    assert json.loads((out / "summary.json").read_text())["steps"] == 4 and (out / "metrics.jsonl").read_text() == before
    assert_same_weights(lm.finished / "final", out / "final")


def without_a_tensor(path: Path) -> None:
    """Rewrite a safetensors file without one of its tensors: it reads, but the model would lack that weight."""
    weights = load_file(path)
    del weights["model.layers.0.mlp.down_proj.weight"]
    save_file(weights, path, metadata={"format": "pt"})


def as_before_manifests(checkpoint: Path) -> None:
    """Make ``checkpoint`` one that grpo-lm wrote before manifests: no manifest.json, and no mark of one in trainer_state.pt."""
    (checkpoint / "manifest.json").unlink()
    state = load_trainer_state(checkpoint)
    del state["manifest"]
    torch.save(state, checkpoint / "trainer_state.pt")


# Each case: the file of checkpoint-4 that is damaged, how, and what the warning says of it (a prefix, where the
# sizes or the exception's own words follow): from the manifest, and, for a checkpoint written before manifests, from the
# loaders.
LM_DAMAGE: dict[str, tuple[str, Callable[[Path], object], str, str]] = {
    "truncated_trainer_state": ("trainer_state.pt", truncate, "is truncated or corrupt (100 bytes, where manifest.json lists ",
                                "is truncated or corrupt (RuntimeError: PytorchStreamReader failed reading zip archive"),
    "garbage_trainer_state": ("trainer_state.pt", garbage, "is corrupt (its SHA-256 is not the one manifest.json lists)",
                              "is truncated or corrupt ("),
    "missing_trainer_state": ("trainer_state.pt", Path.unlink, "is missing", "is missing"),
    "missing_weights": ("model/model.safetensors", Path.unlink, "is missing", "is missing"),
    "truncated_weights": ("model/model.safetensors", lambda path: truncate(path, 100_000),
                          "is truncated or corrupt (100000 bytes, where manifest.json lists ",
                          "is truncated or corrupt (SafetensorError: Error while deserializing header"),
    "weights_lacking_a_tensor": ("model/model.safetensors", without_a_tensor, "is truncated or corrupt (",
                                 "lacks 1 of the model's weights (model.layers.0.mlp.down_proj.weight, ...)"),
}


@pytest.mark.parametrize("with_manifest", [True, False], ids=["manifest", "before_manifests"])
@pytest.mark.parametrize("name, damage, found, loaders_found", [pytest.param(*v, id=k) for k, v in LM_DAMAGE.items()])
def test_each_kind_of_damage_is_named_in_one_warning_and_falls_back(name, damage, found, loaders_found, with_manifest, lm, tmp_path,
                                                                    tiny_model_dir):
    """What --resume reads first (resume_checkpoint, with LM mode's weight check): every kind of damage is one warning."""
    out = lm_copy(lm, tmp_path)
    damaged = out / "checkpoint-4" / name
    if not with_manifest:
        as_before_manifests(out / "checkpoint-4")
    problem = found if with_manifest else loaders_found
    damage(damaged)
    model = AutoModelForCausalLM.from_pretrained(tiny_model_dir)
    lines: list[str] = []
    checkpoint, state = resume_checkpoint(out, lambda c: load_model_weights(model, c / "model"), lines.append)
    [warning] = lines
    start, end = f"warning: resume: '{damaged}' {problem}", f"; falling back to {out}/checkpoint-2"
    assert warning.startswith(start) and warning.endswith(end) and ";" not in warning[len(start):-len(end)], warning
    assert checkpoint == out / "checkpoint-2" and state["step"] == 2


def test_a_damaged_lm_checkpoint_falls_back_to_the_one_before(lm, tmp_path):
    """Through the console script: steps 3 and 4 are done again from checkpoint-2, so the run is the straight one, step for step."""
    out = lm_copy(lm, tmp_path)
    damaged = out / "checkpoint-4" / "model" / "model.safetensors"
    truncate(damaged, 100_000)
    lines = ok(launch(*lm.args(out, 6), "--resume"))
    [warning] = [line for line in lines if line.startswith("warning: resume:")]
    assert warning.startswith(f"warning: resume: '{damaged}' is truncated or corrupt") and warning.endswith(f"falling back to {out}/checkpoint-2")
    assert f"Resumed from {out}/checkpoint-2: continuing from step 2 to step 6, 4 prompts x 4 completions on 1 process(es) -> {out}" in lines
    assert_rows_match(read_jsonl(lm.straight / "metrics.jsonl"), read_jsonl(out / "metrics.jsonl"), "step")
    assert_same_weights(lm.straight / "final", out / "final")
    assert [p.name for p in list_checkpoints(out)] == ["checkpoint-4", "checkpoint-6"] and load_trainer_state(out / "checkpoint-4")["step"] == 4


def test_rotation_after_a_fallback_keeps_the_new_checkpoint_not_the_damaged_later_one(lm, tmp_path):
    """With save_total_limit 1, the checkpoint a resumed run writes below a damaged later one survives the rotation."""
    out = lm_copy(lm, tmp_path)
    garbage(out / "checkpoint-4" / "model" / "model.safetensors")
    lines = ok(launch(*lm.args(out, 3), "--resume", "--save_steps", 1, "--save_total_limit", 1))
    assert any(line.startswith("warning: resume:") and line.endswith(f"falling back to {out}/checkpoint-2") for line in lines)
    # checkpoint-2 rotated out by checkpoint-3; the damaged checkpoint-4 is left for the user until step 4 is saved again.
    assert [p.name for p in list_checkpoints(out)] == ["checkpoint-3", "checkpoint-4"]
    assert load_trainer_state(out / "checkpoint-3")["step"] == 3


def test_no_readable_lm_checkpoint_is_one_line_and_exit_2(lm, tmp_path):
    out = lm_copy(lm, tmp_path)
    truncate(out / "checkpoint-4" / "trainer_state.pt")
    (out / "checkpoint-2" / "model" / "model.safetensors").unlink()
    files = snapshot(out)
    done = launch(*lm.args(out, 6), "--resume")
    assert done.returncode == 2 and done.stdout == "", done.stdout
    [line] = done.stderr.splitlines()
    assert line.startswith(f"grpo-lm train: error: resume: '{out}/checkpoint-4/trainer_state.pt' is truncated or corrupt (100 bytes, where "
                           "manifest.json lists ")
    assert line.endswith(f"; '{out}/checkpoint-2/model/model.safetensors' is missing; no checkpoint in '{out}' can be read, so there is "
                         "nothing to resume from: restore one, or use --overwrite to start again")
    assert snapshot(out) == files


def test_a_longer_schedule_is_recomputed_on_resume():
    """A linear decay over 8 updates, saved after 4 and resumed under a 12-update plan, goes on as the 12-update plan
    would from update 4 (transformers' Trainer does the same); resumed under the same plan it is unchanged."""
    def schedule(total: int) -> torch.optim.lr_scheduler.LambdaLR:
        optimizer = torch.optim.AdamW([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
        return get_scheduler("linear", optimizer, num_warmup_steps=2, num_training_steps=total)

    def run(scheduler: torch.optim.lr_scheduler.LambdaLR, updates: int) -> list[float]:
        rates = []
        for _ in range(updates):
            rates.append(scheduler.optimizer.param_groups[0]["lr"])
            scheduler.optimizer.step()
            scheduler.step()
        return rates

    saved = schedule(8)
    run(saved, 4)
    for total in (8, 12):
        straight = schedule(total)
        expected = run(straight, total)[4:]
        resumed = schedule(total)
        resumed.optimizer.load_state_dict(saved.optimizer.state_dict())
        load_scheduler_state(resumed, saved.state_dict())
        assert run(resumed, total - 4) == pytest.approx(expected), total
    assert expected[0] == pytest.approx(0.8)  # (12 - 4) / (12 - 2), where the 8-update plan stood at (8 - 4) / (8 - 2)


# -------------------------------------------------------------------------------- classic mode ----
@pytest.fixture(scope="module")
def classic(tmp_path_factory) -> SimpleNamespace:
    """A straight CartPole GRPO run of 900 env steps and a finished one of 600 (checkpoints every 2 updates), at a constant rate."""
    root = tmp_path_factory.mktemp("classic_further")

    def args(out: Path, total: int) -> list[object]:
        return ["classic", "--num_generations", 4, "--save_steps", 2, "--anneal_lr", "false", "--progress", "false",
                "--output_dir", out, "--total_timesteps", total]

    ok(launch(*args(root / "straight", 900)))
    ok(launch(*args(root / "finished", 600)))
    return SimpleNamespace(args=args, straight=root / "straight", finished=root / "finished",
                           last=list_checkpoints(root / "finished")[-1].name)


def assert_same_policy(a: Path, b: Path) -> None:
    wa, wb = (torch.load(d / "final_policy.pt", weights_only=True)["policy"] for d in (a, b))
    assert wa.keys() == wb.keys() and all(torch.allclose(wa[k], wb[k], rtol=0, atol=1e-7) for k in wa)


def test_a_finished_classic_run_continues_to_a_larger_total_timesteps_without_redoing_an_update(classic, tmp_path):
    out = Path(shutil.copytree(classic.finished, tmp_path / "run"))
    last = load_trainer_state(out / classic.last)
    before = (out / "metrics.jsonl").read_text()
    assert read_jsonl(out / "metrics.jsonl")[-1]["update"] == last["update"]  # the last update is kept
    lines = ok(launch(*classic.args(out, 900), "--resume"))
    assert lines[0] == (f"Resumed from {out}/{classic.last}: continuing from update {last['update']} ({last['env_steps']} env steps) "
                        "to total_timesteps 900.")
    assert (out / "metrics.jsonl").read_text().startswith(before)
    assert_rows_match(read_jsonl(classic.straight / "metrics.jsonl"), read_jsonl(out / "metrics.jsonl"), "update")
    assert_same_policy(classic.straight, out)
    end = list_checkpoints(out)[-1]
    files = snapshot(out)
    lines = ok(launch(*classic.args(out, 900), "--resume"))
    assert lines == [f"Nothing to do: {end} is the end of the run ({load_trainer_state(end)['env_steps']} env steps, total_timesteps 900); "
                     "raise total_timesteps to train it further"]
    assert snapshot(out) == files


def test_a_damaged_classic_checkpoint_falls_back_to_the_one_before(classic, tmp_path):
    """The console script in classic mode; the other kinds of damage to trainer_state.pt are the LM cases above (the same reader)."""
    damage, problem = truncate, "is truncated or corrupt (100 bytes, where manifest.json lists "
    out = Path(shutil.copytree(classic.finished, tmp_path / "run"))
    previous = list_checkpoints(out)[-2]
    update = load_trainer_state(previous)["update"]
    damage(out / classic.last / "trainer_state.pt")
    lines = ok(launch(*classic.args(out, 900), "--resume"))
    start, end = f"warning: resume: '{out}/{classic.last}/trainer_state.pt' {problem}", f"; falling back to {previous}"
    assert lines[0].startswith(start) and lines[0].endswith(end) and ";" not in lines[0][len(start):-len(end)], lines[0]
    assert lines[1].startswith(f"Resumed from {previous}: continuing from update {update} ")
    assert_rows_match(read_jsonl(classic.straight / "metrics.jsonl"), read_jsonl(out / "metrics.jsonl"), "update")
    assert_same_policy(classic.straight, out)


def test_no_readable_classic_checkpoint_is_one_line_and_exit_2(classic, tmp_path):
    out = Path(shutil.copytree(classic.finished, tmp_path / "run"))
    first, last = list_checkpoints(out)
    garbage(last / "trainer_state.pt")
    (first / "trainer_state.pt").unlink()
    files = snapshot(out)
    done = launch(*classic.args(out, 900), "--resume")
    assert done.returncode == 2 and done.stdout == "", done.stdout
    [line] = done.stderr.splitlines()
    assert line.startswith(f"grpo-lm classic: error: resume: '{last}/trainer_state.pt' is corrupt (its SHA-256 is not the one manifest.json "
                           "lists)")
    assert line.endswith(f"; '{first}/trainer_state.pt' is missing; no checkpoint in '{out}' can be read, so there is nothing to resume "
                         "from: restore one, or use --overwrite to start again")
    assert snapshot(out) == files
