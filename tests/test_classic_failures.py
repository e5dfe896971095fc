"""What a user sees when something goes wrong in classic-control mode: one line, exit status 2, nothing of theirs lost.

Bad input is refused through the CLI before any training, with exactly one line on stderr naming
the field or file, and the output directory exactly as it was. A NaN or inf loss or gradient skips
the optimizer step and, after ``max_nonfinite_steps`` updates in a row with one, stops the run with
its checkpoint intact.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from support import broken_policy_loss, quiet, snapshot, write

import grpo_lm.classic.trainer as trainer_module
from grpo_lm.argparsing import field_docs
from grpo_lm.checkpoints import list_checkpoints, load_trainer_state
from grpo_lm.classic.config import ClassicConfig
from grpo_lm.classic.signals import group_signal
from grpo_lm.classic.trainer import ClassicTrainer
from grpo_lm.cli import main
from grpo_lm.outputs import read_jsonl

BASE = ["--progress", "false", "--num_generations", "4", "--total_timesteps", "300"]


def finished_run(out: Path, *extra: str) -> None:
    """A real short run in ``out``, with a checkpoint after every update."""
    assert main(["classic", *BASE, "--save_steps", "1", "--output_dir", str(out), *extra]) == 0


class Evil:
    """Unpickling this touches a file: what a tampered trainer_state.pt would do with a full pickle load."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def only_checkpoints(tmp: Path, out: Path) -> list[str]:
    """A run killed before it wrote anything but checkpoints: still a run, not to be written over."""
    finished_run(out)
    for path in out.iterdir():
        if path.is_file() and path.name != "notes.txt":
            path.unlink()
    assert list_checkpoints(out)
    return []


def tampered_checkpoint(tmp: Path, out: Path) -> list[str]:
    write(out / "checkpoint-1" / "notes.txt", "")
    torch.save({"update": 1, "payload": Evil(tmp / "pwned")}, out / "checkpoint-1" / "trainer_state.pt")
    return ["--resume"]


# Each row: how to set it up (given the tmp dir and the output dir; returns extra argv) and what the
# one line must say. Every row's output dir already holds a user's file that must survive.
Setup = Callable[[Path, Path], list[str]]
BAD_INPUTS: list[tuple[str, Setup, str]] = [
    ("unknown_env_id", lambda t, o: ["--env_id", "CartPol-v1"],
     "env_id: gymnasium has no environment 'CartPol-v1'; did you mean 'CartPole-v1'"),
    ("observation_space_not_box", lambda t, o: ["--env_id", "Blackjack-v1"],
     "env_id: 'Blackjack-v1' has a Tuple observation space; classic mode needs Box observations"),
    ("init_log_std_on_discrete_env", lambda t, o: ["--init_log_std", "-0.5"],
     "init_log_std: 'CartPole-v1' has a Discrete(2) action space, and init_log_std only sets the Gaussian policy of Box action spaces; "
     "drop it"),
    ("init_log_std_with_overwrite_keeps_the_old_run", lambda t, o: finished_run(o) or ["--init_log_std", "-0.5", "--overwrite"],
     "init_log_std: 'CartPole-v1' has a Discrete(2) action space"),
    ("num_generations_1", lambda t, o: ["--num_generations", "1"], "num_generations: a group needs at least 2 episodes, got 1"),
    ("gamma_out_of_range", lambda t, o: ["--gamma", "1.5"], "gamma: must be in [0, 1], got 1.5"),
    ("malformed_yaml", lambda t, o: ["--config", str(write(t / "bad.yaml", "gamma: [0.9, 1\n"))], "bad.yaml: malformed YAML at line 2"),
    ("unknown_yaml_key", lambda t, o: ["--config", str(write(t / "typo.yaml", "gama: 0.9\n"))],
     "unknown option 'gama'; did you mean 'gamma'?"),
    ("unknown_flag", lambda t, o: ["--save_step", "5"], "command line: unknown option 'save_step'; did you mean 'save_steps'?"),
    ("wrong_type", lambda t, o: ["--save_steps", "ten"], "save_steps: expected int, got 'ten'"),
    ("negative_save_steps", lambda t, o: ["--save_steps", "-1"], "save_steps: must be >= 0, got -1"),
    ("max_nonfinite_steps_0", lambda t, o: ["--max_nonfinite_steps", "0"], "max_nonfinite_steps: must be >= 1, got 0"),
    ("nan_init_log_std", lambda t, o: ["--init_log_std", "nan"], "init_log_std: expected float or null, got 'nan'"),
    ("existing_run_refused", lambda t, o: write(o / "metrics.jsonl", '{"update": 1}\n') and [],
     "output_dir: '{o}' already holds a run; pass --resume to continue it or --overwrite to replace it"),
    ("checkpoint_only_run_refused", only_checkpoints, "output_dir: '{o}' already holds a run"),
    ("resume_without_checkpoint", lambda t, o: ["--resume"], "resume: '{o}' has no checkpoint to resume from; drop --resume"),
    ("resume_and_overwrite", lambda t, o: ["--resume", "--overwrite"], "resume and overwrite: choose one"),
    ("resume_with_another_algo", lambda t, o: finished_run(o) or ["--resume", "--algo", "hybrid_grpo"],
     "algo: {o}/checkpoint-"),
    ("lm_checkpoint", lambda t, o: torch.save({"step": 1}, write(o / "checkpoint-1" / "trainer_state.pt", "")) or ["--resume"],
     "resume: '{o}/checkpoint-1' is not a classic-control checkpoint"),
    ("tampered_checkpoint", tampered_checkpoint, "resume: '{o}/checkpoint-1/trainer_state.pt' holds objects other than tensors"),
]


@pytest.mark.parametrize("setup, message", [pytest.param(s, m, id=i) for i, s, m in BAD_INPUTS])
def test_bad_input_is_one_line_exit_2_and_touches_nothing(setup, message, tmp_path, capsys):
    out = tmp_path / "out"
    write(out / "notes.txt", "the user's own file\n")
    extra = setup(tmp_path, out)
    before = snapshot(out)
    capsys.readouterr()
    assert main(["classic", *BASE, "--output_dir", str(out), *extra]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.endswith("\n"), err
    assert err.startswith("grpo-lm classic: error: ") and "Traceback" not in err
    assert message.format(t=tmp_path, o=out) in err, err
    assert snapshot(out) == before
    assert not (tmp_path / "pwned").exists()  # the tampered checkpoint was never unpickled


def test_every_field_has_a_docstring():
    docs = field_docs(ClassicConfig)
    assert [f.name for f in dataclasses.fields(ClassicConfig) if not docs.get(f.name)] == []


def test_init_log_std_sets_the_gaussian_policy(tmp_path):
    def log_std(**kw: object) -> torch.Tensor:
        trainer = ClassicTrainer(ClassicConfig(env_id="Pendulum-v1", output_dir=str(tmp_path / "run"), progress=False, **kw), log=quiet)
        trainer.collector.close()
        return trainer.policy.log_std.detach()

    assert torch.equal(log_std(), torch.zeros(1)) and torch.equal(log_std(init_log_std=-0.5), torch.full((1,), -0.5))


# ------------------------------------------------------------------------------ runtime faults ----


@pytest.mark.parametrize("kind", ["loss", "gradient"])
def test_nonfinite_optimizer_step_is_skipped_and_counted(kind, tmp_path, monkeypatch):
    trainer = ClassicTrainer(ClassicConfig(output_dir=str(tmp_path / "run"), progress=False, num_generations=4, algo="hybrid_grpo"),
                             log=quiet)
    batch = trainer.collector.collect(trainer.policy, trainer.generator)
    adv, _ = group_signal(batch, trainer.cfg, trainer.ema, trainer.generator)
    args = (batch.obs, batch.actions, batch.logp, adv[batch.episode_index])
    before = [p.detach().clone() for p in trainer.params]
    with monkeypatch.context() as m:
        m.setattr(trainer_module, "policy_loss", broken_policy_loss(trainer_module.policy_loss, kind))
        stats = trainer.optimize(*args)
    assert stats["nonfinite_skipped"] == trainer.cfg.num_iterations * trainer.cfg.num_minibatches and trainer.nonfinite_streak == 1
    assert all(torch.equal(b, p) for b, p in zip(before, trainer.params))  # no step, no NaN written
    assert not trainer.optimizer.state_dict()["state"] and all(p.grad is None for p in trainer.params)
    # The same batch with the fault gone is a real update, and the streak is over.
    stats = trainer.optimize(*args)
    assert stats["nonfinite_skipped"] == 0 and trainer.nonfinite_streak == 0
    assert not all(torch.equal(b, p) for b, p in zip(before, trainer.params))
    trainer.collector.close()


def test_nonfinite_streak_stops_the_run_with_its_checkpoint(tmp_path, monkeypatch, capsys):
    out = tmp_path / "run"
    # One optimizer step per update, so the broken loss's calls count updates.
    args = ["classic", "--progress", "false", "--output_dir", str(out), "--num_generations", "4", "--total_timesteps", "600",
            "--num_iterations", "1", "--num_minibatches", "1", "--save_steps", "2", "--max_nonfinite_steps", "2"]
    with monkeypatch.context() as m:
        m.setattr(trainer_module, "policy_loss", broken_policy_loss(trainer_module.policy_loss, "loss", from_call=3))  # updates 3 and 4 are NaN
        assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == (f"grpo-lm classic: error: max_nonfinite_steps: 2 updates in a row (through update 4) had an optimizer step with a "
                       f"NaN or inf loss or gradient, each skipped, so the run stopped; {out}/checkpoint-2 is intact. Lower learning_rate, "
                       "check the environment's observations and rewards for NaN/inf, or raise max_nonfinite_steps")
    rows = read_jsonl(out / "metrics.jsonl")
    assert [(r["update"], r["nonfinite_skipped"], r["policy_loss"] is None) for r in rows] == [
        (1, 0, False), (2, 0, False), (3, 1, True), (4, 1, True)]
    assert [p.name for p in list_checkpoints(out)] == ["checkpoint-2"] and not (out / "summary.json").exists()
    state = load_trainer_state(out / "checkpoint-2")
    assert state["update"] == 2 and all(torch.isfinite(w).all() for w in state["policy"].values())
    # Once the fault is gone, --resume finishes the run from checkpoint-2.
    assert main([*args, "--resume"]) == 0
    rows = read_jsonl(out / "metrics.jsonl")
    assert [r["update"] for r in rows] == list(range(1, len(rows) + 1)) and len(rows) > 4
    assert all(r["nonfinite_skipped"] == 0 for r in rows)
