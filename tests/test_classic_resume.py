"""Classic-control checkpoints: what they hold, that a crashed, killed or signalled run resumes exactly, and PPO's env replay."""

from __future__ import annotations

import dataclasses
import os
import random
import signal
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.envs.classic_control.cartpole import CartPoleEnv
from support import quiet, wait_until

from grpo_lm.checkpoints import list_checkpoints, load_trainer_state
from grpo_lm.classic.config import ClassicConfig
from grpo_lm.classic.policy import Policy, policy_for
from grpo_lm.classic.rollout import StepCollector
from grpo_lm.classic.trainer import ClassicTrainer
from grpo_lm.cli import main
from grpo_lm.outputs import read_jsonl


def assert_same_run(reference: Path, out: Path) -> None:
    """Same metrics.jsonl values (all but the wall-clock sps and wall_seconds) and the same final weights."""
    a, b = read_jsonl(reference / "metrics.jsonl"), read_jsonl(out / "metrics.jsonl")
    assert [r["update"] for r in b] == [r["update"] for r in a] == list(range(1, len(a) + 1))
    for ra, rb in zip(a, b):
        assert ra.keys() == rb.keys()
        for key in ra.keys() - {"sps", "wall_seconds"}:
            assert (ra[key] is None and rb[key] is None) or ra[key] == pytest.approx(rb[key], rel=1e-6, abs=1e-9), (ra["update"], key)
    wa, wb = (torch.load(d / "final_policy.pt", weights_only=True) for d in (reference, out))
    assert wa.keys() == wb.keys()
    for net in wa:
        assert all(torch.allclose(wa[net][k], wb[net][k], rtol=0, atol=1e-7) for k in wa[net]), net


def crash_at(trainer: ClassicTrainer, update: int) -> None:
    """Make ``trainer`` die at the start of ``update``, the way a bug or an OOM kill would, with no checkpoint of its own."""
    real = trainer.collector.collect

    def collect(*args, **kwargs):
        if trainer.update + 1 == update:
            raise RuntimeError("simulated crash")
        return real(*args, **kwargs)

    trainer.collector.collect = collect  # type: ignore[method-assign]


# Each case carries state across updates in its own way: the EMA baseline, start-state seeds and
# observation statistics; the critic; mid-episode PPO environments with observation statistics,
# whose 200-step episodes end and restart from seedless resets (the discrete replay is tested on
# the collector below).
RESUME_CASES = {
    "grpo_ema_start_state_normalized": dict(algo="grpo", baseline="ema", scale_rewards="batch", group_by="start_state",
                                            normalize_observation=True, total_timesteps=600),
    "hybrid_grpo": dict(algo="hybrid_grpo", total_timesteps=600),
    "ppo_pendulum_normalized": dict(algo="ppo", env_id="Pendulum-v1", num_envs=2, num_steps=64, normalize_observation=True,
                                    total_timesteps=768),
}


@pytest.mark.parametrize("overrides", [pytest.param(v, id=k) for k, v in RESUME_CASES.items()])
def test_crashed_run_resumes_to_the_same_result(overrides, tmp_path):
    kw = {"num_generations": 4, "save_steps": 2, "progress": False, "seed": 3, **overrides}
    ClassicTrainer(ClassicConfig(output_dir=str(tmp_path / "ref"), **kw), log=quiet).train()
    cfg = ClassicConfig(output_dir=str(tmp_path / "run"), **kw)
    trainer = ClassicTrainer(cfg, log=quiet)
    crash_at(trainer, 4)
    with pytest.raises(RuntimeError, match="simulated crash"):
        trainer.train()
    out = tmp_path / "run"
    assert [r["update"] for r in read_jsonl(out / "metrics.jsonl")] == [1, 2, 3]
    assert [p.name for p in list_checkpoints(out)] == ["checkpoint-2"]
    log: list[str] = []
    env_steps = load_trainer_state(out / "checkpoint-2")["env_steps"]
    ClassicTrainer(dataclasses.replace(cfg, resume=True), log=log.append).train()
    assert log[0] == f"Resumed from {out}/checkpoint-2: continuing from update 2 ({env_steps} env steps) to total_timesteps {cfg.total_timesteps}."
    assert len(read_jsonl(tmp_path / "ref" / "metrics.jsonl")) >= 5  # the resumed part is more than the update in flight
    assert_same_run(tmp_path / "ref", out)


def test_checkpoint_holds_the_whole_trainer_state_as_plain_data(tmp_path):
    out = tmp_path / "run"
    (out / "notes.txt").parent.mkdir()
    (out / "notes.txt").write_text("the user's own file\n")
    cfg = ClassicConfig(output_dir=str(out), progress=False, algo="hybrid_grpo", num_generations=4, total_timesteps=500,
                        save_steps=1, save_total_limit=2)
    ClassicTrainer(cfg, log=quiet).train()
    rows = read_jsonl(out / "metrics.jsonl")
    last = len(rows)
    # Every update saved one, the last too (so that the run can be trained further); the newest two are kept, no temporary is left.
    assert [p.name for p in list_checkpoints(out)] == [f"checkpoint-{last - 1}", f"checkpoint-{last}"]
    assert len([p for p in out.iterdir() if "checkpoint" in p.name]) == 2
    state = torch.load(out / f"checkpoint-{last - 1}" / "trainer_state.pt", weights_only=True)
    assert state.keys() == {"update", "env_steps", "wall_seconds", "run", "policy", "critic", "optimizer", "generator", "collector",
                            "tracker", "ema", "nonfinite_streak", "rng", "manifest"}
    assert state["update"] == last - 1 and state["env_steps"] == rows[-2]["env_steps"]
    assert len(state["tracker"]["history"]) == sum(r["episodes"] for r in rows[:-1])
    assert state["ema"]["count"] == last - 1 and state["collector"]["seed_rng"]["bit_generator"] == "PCG64"
    assert state["rng"].keys() == {"python", "numpy", "torch", "cuda"} and state["run"]["algo"] == "hybrid_grpo"
    # --overwrite removes the run's files and checkpoints, and nothing else of the user's.
    ClassicTrainer(dataclasses.replace(cfg, overwrite=True, save_steps=0, total_timesteps=100), log=quiet).train()
    assert sorted(p.name for p in out.iterdir()) == ["config.json", "final_policy.pt", "learning_curve.png", "metrics.jsonl", "notes.txt",
                                                     "summary.json"]


def test_sigterm_checkpoints_at_the_update_boundary_and_resume_matches(tmp_path, monkeypatch, capfd):
    args = ["classic", "--progress", "false", "--num_generations", "4", "--total_timesteps", "800", "--save_steps", "0"]
    assert main([*args, "--output_dir", str(tmp_path / "ref")]) == 0
    out = tmp_path / "run"
    real, calls = ClassicTrainer.update_episodes, []

    def update_then_signal(self):
        result = real(self)
        calls.append(1)
        if len(calls) == 3:
            signal.raise_signal(signal.SIGTERM)  # arrives mid-update; the update still finishes
        return result

    with monkeypatch.context() as m:
        m.setattr(ClassicTrainer, "update_episodes", update_then_signal)
        capfd.readouterr()
        assert main([*args, "--output_dir", str(out)]) == 143
    err = capfd.readouterr().err.strip().splitlines()  # capfd: the handler's notice is written straight to fd 2
    assert err == ["SIGTERM received: saving a checkpoint when this update ends (send it again to stop at once, without one)",
                   f"grpo-lm classic: stopped by SIGTERM after update 3; checkpoint saved to {out}/checkpoint-3, continue with --resume"]
    assert [p.name for p in list_checkpoints(out)] == ["checkpoint-3"] and not (out / "summary.json").exists()
    assert main([*args, "--output_dir", str(out), "--resume"]) == 0
    assert_same_run(tmp_path / "ref", out)


# ------------------------------------------------------------ PPO's environments, replayed

class ResetFromPythonRandom(CartPoleEnv):
    """CartPole whose start state comes from Python's global RNG, not its own seeded one: not replayable."""

    def reset(self, *, seed=None, options=None):
        obs, info = super().reset(seed=seed, options=options)
        self.state = np.array([random.uniform(-0.05, 0.05) for _ in range(4)])
        return np.array(self.state, dtype=np.float32), info


if "test/ResetFromPythonRandom-v0" not in gym.registry:
    gym.register("test/ResetFromPythonRandom-v0", entry_point=ResetFromPythonRandom, max_episode_steps=500)


@pytest.mark.parametrize("env_id, normalize", [("CartPole-v1", False), ("Pendulum-v1", True)])
def test_step_collector_replays_to_the_same_rollout(env_id, normalize):
    def collector() -> StepCollector:
        return StepCollector(env_id, num_envs=3, seed=0, normalize_observation=normalize)

    first = collector()
    policy = policy_for(first.observation_space, first.action_space, [8])
    gen = torch.Generator().manual_seed(0)
    first.collect(policy, 150, gen)  # CartPole episodes end and restart from seedless resets inside these steps
    state, gen_state = first.state_dict(), gen.get_state()
    expected = first.collect(policy, 100, gen)
    second = collector()
    assert second.load_state_dict(state) == []
    resumed_gen = torch.Generator()
    resumed_gen.set_state(gen_state)
    again = second.collect(policy, 100, resumed_gen)
    for name in ("obs", "actions", "rewards", "next_obs", "terminated", "episode_end"):
        assert torch.equal(getattr(expected, name), getattr(again, name)), name
    assert expected.finished == again.finished


def test_an_env_that_does_not_replay_is_reported():
    first = StepCollector("test/ResetFromPythonRandom-v0", num_envs=2, seed=0)
    first.collect(Policy(4, [8], n_actions=2), 60, torch.Generator().manual_seed(0))
    state = first.state_dict()
    random.seed(12345)  # the resumed process's Python RNG is not the one the run had
    assert StepCollector("test/ResetFromPythonRandom-v0", num_envs=2, seed=0).load_state_dict(state) == [0, 1]


# ------------------------------------------------------------ kills and signals, in a real process

PACED_CLI = '''
import os
import sys
import time

from gymnasium.envs.classic_control.cartpole import CartPoleEnv

from grpo_lm.cli import main

reset = CartPoleEnv.reset


def paced_reset(self, *args, **kwargs):
    """CartPole-v1 unchanged, but slow enough to reset that a test can stop the run mid-way."""
    time.sleep(float(os.environ["GRPO_TEST_PACE"]))
    return reset(self, *args, **kwargs)


CartPoleEnv.reset = paced_reset
sys.exit(main(sys.argv[1:]))
'''


def paced_args(out: Path) -> list[str]:
    """CartPole-v1 GRPO, about 20 updates, a checkpoint every 2."""
    return ["classic", "--env_id", "CartPole-v1", "--num_generations", "4", "--total_timesteps", "2000", "--save_steps", "2",
            "--progress", "false", "--output_dir", str(out)]


@pytest.fixture(scope="module")
def paced(tmp_path_factory) -> tuple[Path, Path]:
    """The pacing launcher, and the same run left alone (in this process: pacing changes no number)."""
    root = tmp_path_factory.mktemp("classic_paced")
    launcher = root / "paced_cli.py"
    launcher.write_text(PACED_CLI)
    assert main(paced_args(root / "reference")) == 0
    return launcher, root / "reference"


def start_run(launcher: Path, args: list[str], tmp_path: Path) -> tuple[subprocess.Popen, Path]:
    """``grpo-lm classic`` in a child process, each environment reset taking 20 ms."""
    env = {**os.environ, "GRPO_TEST_PACE": "0.02"}
    log = (tmp_path / "child.log").open("w")
    return subprocess.Popen([sys.executable, str(launcher), *args], stdout=log, stderr=subprocess.STDOUT, env=env, cwd=tmp_path), \
        tmp_path / "child.log"


def test_sigkill_mid_run_then_resume_matches_the_uninterrupted_run(paced, tmp_path):
    launcher, reference = paced
    out = tmp_path / "run"
    proc, log = start_run(launcher, paced_args(out), tmp_path)
    wait_until(lambda: bool(list_checkpoints(out)), proc, log)
    proc.kill()  # SIGKILL: no handler runs, nothing is flushed or saved
    assert proc.wait(timeout=60) == -signal.SIGKILL
    assert not (out / "summary.json").exists() and list_checkpoints(out)
    assert main([*paced_args(out), "--resume"]) == 0
    assert_same_run(reference, out)


def test_sigint_saves_a_checkpoint_and_exits_130(paced, tmp_path):
    launcher, reference = paced
    out = tmp_path / "run"
    proc, log = start_run(launcher, paced_args(out), tmp_path)
    wait_until(lambda: (out / "metrics.jsonl").is_file() and (out / "metrics.jsonl").read_text().count("\n") >= 1, proc, log)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=60) == 130, log.read_text()
    checkpoint = list_checkpoints(out)[-1]
    update = load_trainer_state(checkpoint)["update"]
    assert checkpoint.name == f"checkpoint-{update}" and [r["update"] for r in read_jsonl(out / "metrics.jsonl")] == list(range(1, update + 1))
    text = log.read_text()
    assert text.strip().splitlines()[-1] == (
        f"grpo-lm classic: stopped by SIGINT after update {update}; checkpoint saved to {checkpoint}, continue with --resume")
    assert "Traceback" not in text and not (out / "summary.json").exists()
    assert main([*paced_args(out), "--resume"]) == 0
    assert_same_run(reference, out)
