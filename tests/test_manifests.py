"""Checkpoint manifests (grpo_lm/manifests.py): a byte flipped inside a tensor's data, in each kind of checkpoint file, is
found before the checkpoint is loaded and costs one warning and a fallback; rotation deletes a damaged checkpoint first.

Every flip below is first shown to load without error (so only the manifest can catch it), then resumed from.
The LM runs are in-process (``grpo_lm.cli.main``), the DCP checkpoints are written on a single-process gloo group.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
import torch.distributed as torch_dist
from safetensors.torch import load_file
from support import old_default_flags, snapshot
from transformers import AutoModelForCausalLM

from grpo_lm import manifests
from grpo_lm.checkpoints import FLAGS, checkpoint_dirs, load_model_weights, load_trainer_state, resume_checkpoint, write_checkpoint
from grpo_lm.cli import main
from grpo_lm.lm import fsdp
from grpo_lm.lm.run_dir import resume_point

LENGTH_REWARD = '''
def near_two(completions, **kwargs):
    """-|len - 2| / 4: completions' lengths differ within a group, so every update moves the weights and the Adam moments."""
    return [-abs(len(c) - 2) / 4 for c in completions]
'''
CORRUPT = "is corrupt (its SHA-256 is not the one manifest.json lists)"


def flip_inside(path: Path, tensor: torch.Tensor) -> None:
    """Flip the lowest bit of one byte in the middle of ``tensor``'s data as ``path`` stores it (found by its bytes)."""
    data = bytearray(path.read_bytes())
    raw = tensor.detach().contiguous().view(torch.uint8).numpy().tobytes()
    at = data.find(raw)
    assert at >= 0 and data.find(raw, at + 1) < 0, "the tensor's bytes are not in the file once"
    data[at + len(raw) // 2] ^= 1
    path.write_bytes(bytes(data))


def assert_one_warning_and_fallback(lines: list[str], damaged: Path, problem: str, previous: Path) -> None:
    assert lines == [f"warning: resume: '{damaged}' {problem}; falling back to {previous}"]


# ------------------------------------------------------------------------------------------ LM mode ----
@pytest.fixture(scope="module")
def lm(tiny_model_dir, sevens_jsonl, tmp_path_factory) -> SimpleNamespace:
    """A 2-step run with a checkpoint at each step, made in-process as ``grpo-lm train`` makes it."""
    root = tmp_path_factory.mktemp("manifests")
    plugin = root / "near_two.py"
    plugin.write_text(LENGTH_REWARD)

    def args(out: Path, max_steps: int, *extra: object) -> list[str]:
        return [str(a) for a in ["train", *old_default_flags(), "--model_name_or_path", tiny_model_dir, "--dataset_name", sevens_jsonl,
                                 "--output_dir", out, "--reward_funcs", f"{plugin}:near_two", "--num_generations", 4,
                                 "--prompts_per_step", 4, "--max_completion_length", 4, "--eval_strategy", "no",
                                 "--log_completions_steps", 0, "--save_steps", 1, "--save_total_limit", 0,
                                 "--learning_rate", 3e-3, "--max_steps", max_steps, *extra]]

    assert main(args(root / "run", 2)) == 0
    return SimpleNamespace(args=args, run=root / "run")


@pytest.fixture
def run(lm, tmp_path) -> Path:
    return Path(shutil.copytree(lm.run, tmp_path / "run"))


def test_a_checkpoint_lists_every_file_with_its_size_and_sha256(run):
    checkpoint = run / "checkpoint-2"
    listed = json.loads((checkpoint / "manifest.json").read_text())
    files = sorted(p.relative_to(checkpoint).as_posix() for p in checkpoint.rglob("*") if p.is_file() and p.name != "manifest.json")
    assert listed["format"] == 1 and listed["algorithm"] == "sha256" and sorted(listed["files"]) == files
    assert {"trainer_state.pt", "model/model.safetensors", "model/config.json"} <= set(files)
    weights = checkpoint / "model" / "model.safetensors"
    assert listed["files"]["model/model.safetensors"] == {"size": weights.stat().st_size, "sha256": manifests.sha256(weights)}
    assert load_trainer_state(checkpoint)["manifest"] is True  # so a checkpoint that lost its manifest is not read unverified
    assert not list(run.glob(".checkpoint-*")) and not list(checkpoint.glob("*.tmp"))


def weights_tensor(checkpoint: Path) -> tuple[Path, torch.Tensor]:
    path = checkpoint / "model" / "model.safetensors"
    return path, load_file(path)["model.layers.0.mlp.down_proj.weight"].clone()  # not a view of the file, which is rewritten


def adam_moment(checkpoint: Path) -> tuple[Path, torch.Tensor]:
    path = checkpoint / "trainer_state.pt"
    return path, torch.load(path, weights_only=True)["optimizer"]["state"][0]["exp_avg"]


def rng_state(checkpoint: Path) -> tuple[Path, torch.Tensor]:
    path = checkpoint / "trainer_state.pt"
    return path, torch.load(path, weights_only=True)["rng"]["torch"]


@pytest.mark.parametrize("find", [weights_tensor, adam_moment, rng_state], ids=["weights", "optimizer_state", "trainer_state"])
def test_a_flipped_byte_in_a_tensor_is_found_before_loading_and_falls_back(find, run, tiny_model_dir):
    checkpoint = run / "checkpoint-2"
    path, tensor = find(checkpoint)
    flip_inside(path, tensor)
    model = AutoModelForCausalLM.from_pretrained(tiny_model_dir)
    # Without the manifest the damage loads: one element of the tensor differs, and nothing says so.
    _, changed = find(checkpoint)
    assert (changed.view(torch.uint8) != tensor.view(torch.uint8)).sum() == 1
    load_model_weights(model, checkpoint / "model")
    lines: list[str] = []
    found, state = resume_point(run, True, model, sharded=False, use_peft=False, log=lines.append, names=FLAGS)
    assert_one_warning_and_fallback(lines, path, CORRUPT, run / "checkpoint-1")
    assert found == run / "checkpoint-1" and state["step"] == 1


def test_a_checkpoint_that_lost_its_manifest_falls_back_and_one_written_before_manifests_is_read_unverified(run, tiny_model_dir):
    model = AutoModelForCausalLM.from_pretrained(tiny_model_dir)
    (run / "checkpoint-2" / "manifest.json").unlink()
    lines: list[str] = []
    found, _ = resume_point(run, True, model, sharded=False, use_peft=False, log=lines.append, names=FLAGS)
    assert_one_warning_and_fallback(lines, run / "checkpoint-2" / "manifest.json", "is missing", run / "checkpoint-1")
    # As an older grpo-lm wrote it: no manifest, no mark in trainer_state.pt. Its loaders still check what they can.
    state = load_trainer_state(run / "checkpoint-2")
    del state["manifest"]
    torch.save(state, run / "checkpoint-2" / "trainer_state.pt")
    found, state = resume_point(run, True, model, sharded=False, use_peft=False, log=lines.append, names=FLAGS)
    assert found == run / "checkpoint-2" and state["step"] == 2 and len(lines) == 1


def test_rotation_deletes_the_damaged_checkpoint_a_resume_fell_back_past_not_the_intact_one(lm, run, capsys):
    """The issue's case: resuming past a damaged checkpoint-2 from checkpoint-1 and saving checkpoint-3 with save_total_limit 2
    deleted checkpoint-1 and kept the damaged checkpoint-2. Now the damaged one goes, and the two kept are intact."""
    path, tensor = weights_tensor(run / "checkpoint-2")
    flip_inside(path, tensor)
    capsys.readouterr()
    assert main(lm.args(run, 3, "--resume", "--save_steps", 3, "--save_total_limit", 2)) == 0
    out = capsys.readouterr().out.splitlines()
    assert [line for line in out if line.startswith("warning: resume:")] == [
        f"warning: resume: '{path}' {CORRUPT}; falling back to {run}/checkpoint-1"]
    assert any(line.startswith(f"Resumed from {run}/checkpoint-1: continuing from step 1 to step 3") for line in out)
    assert [p.name for p in checkpoint_dirs(run)] == ["checkpoint-1", "checkpoint-3"]
    assert all(manifests.mismatch(p) is None for p in checkpoint_dirs(run))


def test_no_intact_checkpoint_is_one_line_and_exit_2(lm, run, capsys):
    weights, tensor = weights_tensor(run / "checkpoint-2")
    flip_inside(weights, tensor)
    state, moment = adam_moment(run / "checkpoint-1")
    flip_inside(state, moment)
    files = snapshot(run)
    capsys.readouterr()
    assert main(lm.args(run, 3, "--resume")) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.splitlines() == [
        f"grpo-lm train: error: resume: '{weights}' {CORRUPT}; '{state}' {CORRUPT}; no checkpoint in '{run}' can be read, so "
        "there is nothing to resume from: restore one, or use --overwrite to start again"]
    assert snapshot(run) == files


# ------------------------------------------------------------------------------------- FSDP2 (DCP) ----
@pytest.fixture
def sharded_run(tiny_model_dir, tmp_path) -> Iterator[tuple[Path, torch.nn.Module, torch.optim.Optimizer]]:
    """Two DCP checkpoints of the tiny model sharded on a single-process gloo group, after an AdamW step (so the shards hold
    the weights and both Adam moments), written by the trainer's own fsdp.save_checkpoint; the group is gone afterwards."""
    assert not torch_dist.is_initialized()
    try:
        model = fsdp.shard(AutoModelForCausalLM.from_pretrained(tiny_model_dir), torch.device("cpu"), True)
        optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)
        model(torch.tensor([[1, 2, 3]]), labels=torch.tensor([[1, 2, 3]])).loss.backward()
        optimizer.step()
        for step in (1, 2):
            fsdp.save_checkpoint(tmp_path, step, model, optimizer, {"step": step}, keep=0, is_main=True)
        yield tmp_path, model, optimizer
    finally:
        torch_dist.destroy_process_group()


def test_a_flipped_byte_in_a_dcp_shard_is_found_before_dcp_loads_it(sharded_run):
    out, model, optimizer = sharded_run
    shard = out / "checkpoint-2" / "sharded" / "__0_0.distcp"
    assert shard.is_file() and "sharded/__0_0.distcp" in json.loads((out / "checkpoint-2" / "manifest.json").read_text())["files"]
    weight = model.get_parameter("model.layers.0.mlp.down_proj.weight").to_local()
    flip_inside(shard, weight)
    fsdp.load_checkpoint(out / "checkpoint-2", model, optimizer)  # DCP loads the damage without a word
    lines: list[str] = []
    found, state = resume_point(out, True, model, sharded=True, use_peft=False, log=lines.append, names=FLAGS)
    assert_one_warning_and_fallback(lines, shard, CORRUPT, out / "checkpoint-1")
    assert found == out / "checkpoint-1" and state["step"] == 1


# -------------------------------------------------------------------------- the manifest itself ----
def write_three(out: Path) -> None:
    for step in (1, 2, 3):
        write_checkpoint(out, step, {"step": step, "weights": torch.full((256,), float(step))}, keep=2)


def test_rotation_hashes_only_the_checkpoint_it_writes_and_deletes_a_changed_damaged_one_first(tmp_path, monkeypatch):
    out = tmp_path / "run"
    write_three(out)
    assert [p.name for p in checkpoint_dirs(out)] == ["checkpoint-2", "checkpoint-3"]
    hashed: list[Path] = []
    real = manifests.sha256
    monkeypatch.setattr(manifests, "sha256", lambda path: hashed.append(path) or real(path))
    write_checkpoint(out, 4, {"step": 4}, keep=2)  # checkpoint-3 was written by this process, unchanged since: not hashed again
    assert hashed == [out / ".checkpoint-4.tmp" / "trainer_state.pt"]
    # checkpoint-4 damaged in place, which gives it a new modification time: the rotation hashes it, finds it damaged and
    # deletes it, and keeps checkpoint-3 (the older one, intact) with the new one.
    path = out / "checkpoint-4" / "trainer_state.pt"
    written = path.stat()
    flip_inside(path, torch.load(path, weights_only=True)["rng"]["torch"])
    os.utime(path, ns=(written.st_atime_ns, written.st_mtime_ns + 10**9))  # a later time, whatever the clock's resolution
    hashed.clear()
    write_checkpoint(out, 5, {"step": 5}, keep=2)
    assert hashed == [out / ".checkpoint-5.tmp" / "trainer_state.pt", path]
    assert [p.name for p in checkpoint_dirs(out)] == ["checkpoint-3", "checkpoint-5"]


@pytest.mark.parametrize("damage, name, problem", [
    (lambda c: (c / "notes.txt").write_text("added"), "notes.txt", "is not in manifest.json (it was added after the checkpoint was written)"),
    (lambda c: (c / "trainer_state.pt").unlink(), "trainer_state.pt", "is missing"),
    (lambda c: (c / "trainer_state.pt").write_bytes((c / "trainer_state.pt").read_bytes()[:100]), "trainer_state.pt",
     "is truncated or corrupt (100 bytes, where manifest.json lists {size})"),
    (lambda c: (c / "manifest.json").write_text('{"files": '), "manifest.json", "is truncated or corrupt (JSONDecodeError)"),
], ids=["added_file", "missing_file", "truncated_file", "truncated_manifest"])
def test_each_mismatch_is_named(damage, name, problem, tmp_path):
    out = tmp_path / "run"
    write_three(out)
    checkpoint = out / "checkpoint-3"
    size = (checkpoint / "trainer_state.pt").stat().st_size
    assert manifests.mismatch(checkpoint) is None
    damage(checkpoint)
    assert manifests.mismatch(checkpoint) == (checkpoint / name, problem.format(size=size))
    lines: list[str] = []
    found, state = resume_checkpoint(out, log=lines.append)
    assert_one_warning_and_fallback(lines, checkpoint / name, problem.format(size=size), out / "checkpoint-2")
    assert found == out / "checkpoint-2" and state["step"] == 2 and os.path.isdir(checkpoint)
