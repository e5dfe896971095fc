"""Classic-control mode: returns, episode boundaries, grouping, the shared core, determinism, learning."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

import grpo_lm.advantages
import grpo_lm.classic.signals as classic_signals
import grpo_lm.classic.trainer as classic_trainer
import grpo_lm.lm.rollouts as lm_rollouts
import grpo_lm.lm.update as lm_update
import grpo_lm.losses
from grpo_lm.argparsing import parse_args
from grpo_lm.classic.config import ClassicConfig
from grpo_lm.classic.policy import Policy
from grpo_lm.classic.returns import discounted_return, gae, hybrid_advantages
from grpo_lm.classic.rollout import EpisodeCollector, StepCollector, make_env
from grpo_lm.classic.run_log import ReturnTracker
from grpo_lm.classic.trainer import ClassicTrainer
from grpo_lm.cli import main
from grpo_lm.errors import ConfigError
from grpo_lm.outputs import read_jsonl

PRESETS = Path(__file__).parent.parent / "configs" / "classic"


def run(tmp_path, name: str = "run", **overrides) -> tuple[ClassicTrainer, dict]:
    cfg = ClassicConfig(output_dir=str(tmp_path / name), progress=False, **overrides)
    trainer = ClassicTrainer(cfg, log=lambda *_: None)
    return trainer, trainer.train()


# ---------------------------------------------------------------- returns


@pytest.mark.parametrize(("rewards", "gamma", "expected"), [
    ([1.0] * 5, 1.0, 5.0),                      # gamma = 1: the plain sum
    ([1.0, 2.0, 3.0], 0.5, 1 + 1.0 + 0.75),     # 1 + 0.5*2 + 0.25*3
    ([4.0, 7.0, 9.0], 0.0, 4.0),                # gamma = 0: only the first reward
    ([-1.0, -1.0], 0.9, -1.9),
])
def test_discounted_return_hand_values(rewards, gamma, expected):
    assert discounted_return(torch.tensor(rewards), gamma) == pytest.approx(expected)


def test_discounted_return_of_a_long_cartpole_episode_is_the_geometric_sum():
    # 500 rewards of 1 at gamma 0.99: (1 - 0.99^500) / (1 - 0.99)
    assert discounted_return(torch.ones(500), 0.99) == pytest.approx((1 - 0.99**500) / 0.01, rel=1e-9)


def test_gae_does_not_leak_across_episodes_and_bootstraps_only_truncations():
    # One environment, 4 steps: episode A = steps 0-1 (terminated), episode B = steps 2-3 (truncated).
    r = torch.tensor([[1.0], [1.0], [1.0], [1.0]])
    v = torch.zeros(4, 1)
    next_v = torch.tensor([[0.0], [99.0], [0.0], [10.0]])  # 99 after a termination must be ignored
    term = torch.tensor([[0.0], [1.0], [0.0], [0.0]])
    end = torch.tensor([[0.0], [1.0], [0.0], [1.0]])
    adv = gae(r, v, next_v, term, end, gamma=1.0, gae_lambda=1.0).flatten().tolist()
    assert adv == [2.0, 1.0, 12.0, 11.0]  # A: 1+1, 1 ; B: 1+1+10, 1+10


def test_gae_with_lambda_zero_is_the_one_step_td_error():
    r, v = torch.tensor([[1.0], [2.0]]), torch.tensor([[0.5], [0.25]])
    next_v = torch.tensor([[0.25], [3.0]])
    adv = gae(r, v, next_v, torch.zeros(2, 1), torch.zeros(2, 1), gamma=0.9, gae_lambda=0.0).flatten()
    assert adv.tolist() == pytest.approx([1 + 0.9 * 0.25 - 0.5, 2 + 0.9 * 3.0 - 0.25])


def test_hybrid_advantage_is_bounded_group_term_plus_standardised_critic_term():
    group = torch.tensor([10.0, 10.0, -10.0, -10.0])
    critic = torch.tensor([3.0, 1.0, 3.0, 1.0])  # mean 2, std 1
    out = hybrid_advantages(group, critic).tolist()
    assert out == pytest.approx([math.tanh(10) + 1, math.tanh(10) - 1, -math.tanh(10) + 1, -math.tanh(10) - 1], abs=1e-6)


# ---------------------------------------------------------------- policy


def test_policy_log_probs_match_torch_distributions():
    torch.manual_seed(0)
    obs = torch.randn(5, 3)
    cat = Policy(3, [8], n_actions=4)
    actions, logp = cat.sample(obs)
    ref = torch.distributions.Categorical(logits=cat.net(obs))
    assert torch.allclose(logp, ref.log_prob(actions), atol=1e-6)
    assert torch.allclose(cat.evaluate(obs, actions)[1], ref.entropy(), atol=1e-6)
    gauss = Policy(3, [8], action_dim=2)
    with torch.no_grad():
        gauss.log_std.fill_(-0.5)
    actions, logp = gauss.sample(obs)
    normal = torch.distributions.Normal(gauss.net(obs), torch.full((2,), math.exp(-0.5)))
    assert torch.allclose(logp, normal.log_prob(actions).sum(-1), atol=1e-5)
    assert torch.allclose(gauss.evaluate(obs, actions)[1], normal.entropy().sum(-1), atol=1e-5)


# ---------------------------------------------------------------- episode boundaries and grouping


def test_each_environment_gives_exactly_one_whole_episode_that_replays_identically():
    collector = EpisodeCollector("CartPole-v1", group_size=4, num_groups=2, group_by="batch", seed=3)
    seeds_rng = np.random.default_rng(3)
    policy = Policy(4, [16], n_actions=2)
    batch = collector.collect(policy, torch.Generator().manual_seed(0))
    expected_seeds = seeds_rng.integers(0, 2**31 - 1, size=8)
    assert batch.lengths.numel() == 8 and int(batch.lengths.sum()) == batch.obs.shape[0] == batch.rewards.numel()
    assert sorted(batch.end_steps)[-1] == int(batch.lengths.sum())  # every counted step belongs to an episode
    for k in range(8):
        env = make_env("CartPole-v1")
        obs, _ = env.reset(seed=int(expected_seeds[k]))
        start, n = int(batch.starts[k]), int(batch.lengths[k])
        for t in range(n):
            assert np.array_equal(batch.obs[start + t].numpy(), obs)
            obs, reward, term, trunc, _ = env.step(int(batch.actions[start + t]))
            assert reward == batch.rewards[start + t]
            assert (term or trunc) == (t == n - 1), "an episode ends exactly at its last recorded step"
        assert bool(batch.terminated[k]) == term
        assert np.array_equal(batch.final_obs[k].numpy(), obs)


def test_start_state_grouping_shares_one_start_within_a_group_only():
    def first_obs(group_by: str) -> torch.Tensor:
        batch = EpisodeCollector("CartPole-v1", group_size=3, num_groups=2, group_by=group_by, seed=0).collect(
            Policy(4, [8], n_actions=2), torch.Generator().manual_seed(0))
        return batch.obs[batch.starts]  # [6, 4]

    shared = first_obs("start_state")
    assert torch.equal(shared[0], shared[1]) and torch.equal(shared[1], shared[2])
    assert torch.equal(shared[3], shared[4]) and torch.equal(shared[4], shared[5])
    assert not torch.equal(shared[0], shared[3])
    mixed = first_obs("batch")
    assert len({tuple(row.tolist()) for row in mixed}) == 6


def test_step_collector_resets_at_episode_ends_and_keeps_the_final_observation():
    collector = StepCollector("CartPole-v1", num_envs=2, seed=0)
    roll = collector.collect(Policy(4, [8], n_actions=2), 200, torch.Generator().manual_seed(0))
    ends = roll.episode_end.nonzero().tolist()
    assert ends, "a random CartPole policy ends episodes within 200 steps"
    for t, i in ends:
        if t + 1 < 200:
            fresh = roll.obs[t + 1, i]
            assert fresh.abs().max() <= 0.05, "the step after an episode end starts from a reset state"
            assert not torch.equal(roll.next_obs[t, i], fresh), "next_obs at an end is the final observation, not the reset one"
    assert len(roll.finished) == len(ends)
    assert sum(length for _, length, _ in roll.finished) <= 400


# ---------------------------------------------------------------- one core for both modes


def test_both_modes_use_the_one_advantage_and_loss_functions():
    assert classic_signals.group_advantages is grpo_lm.advantages.group_advantages is lm_rollouts.group_advantages
    assert classic_trainer.policy_loss is grpo_lm.losses.policy_loss is lm_update.policy_loss


def test_classic_grpo_calls_the_shared_core(tmp_path, monkeypatch):
    calls = {"adv": 0, "loss": 0}
    real_adv, real_loss = grpo_lm.advantages.group_advantages, grpo_lm.losses.policy_loss

    def spy_adv(*args, **kwargs):
        calls["adv"] += 1
        return real_adv(*args, **kwargs)

    def spy_loss(*args, **kwargs):
        calls["loss"] += 1
        return real_loss(*args, **kwargs)

    monkeypatch.setattr(classic_signals, "group_advantages", spy_adv)
    monkeypatch.setattr(classic_trainer, "policy_loss", spy_loss)
    trainer, _ = run(tmp_path, total_timesteps=300, num_generations=4, num_iterations=2, num_minibatches=2)
    updates = len(read_jsonl(trainer.output_dir / "metrics.jsonl"))
    assert calls["adv"] == updates and calls["loss"] == updates * 2 * 2


def one_update_advantages(tmp_path, monkeypatch, **overrides) -> tuple:
    """Collect one update's episodes, run the update on them, and return (batch, the [S] advantages it optimised)."""
    seen = {}
    real = ClassicTrainer.optimize

    def spy(self, obs, actions, old_logp, advantages, *args, **kwargs):
        seen["adv"] = advantages.clone()
        return real(self, obs, actions, old_logp, advantages, *args, **kwargs)

    monkeypatch.setattr(ClassicTrainer, "optimize", spy)
    trainer = ClassicTrainer(ClassicConfig(output_dir=str(tmp_path / "r"), progress=False, total_timesteps=10, **overrides),
                             log=lambda *_: None)
    batch = trainer.collector.collect(trainer.policy, trainer.generator)
    trainer.collector.collect = lambda *a, **k: batch  # type: ignore[method-assign]
    trainer.update_episodes()
    return batch, seen["adv"]


def test_an_episode_advantage_is_constant_over_its_steps(tmp_path, monkeypatch):
    batch, adv = one_update_advantages(tmp_path, monkeypatch, num_generations=4)
    for k in range(4):
        start, n = int(batch.starts[k]), int(batch.lengths[k])
        assert torch.unique(adv[start : start + n]).numel() == 1
    returns = torch.tensor([discounted_return(batch.episode_rewards(k), 0.99) for k in range(4)])
    per_episode = adv[batch.starts]
    assert torch.allclose(per_episode, grpo_lm.advantages.group_advantages(returns, 4))


def test_reward_to_go_compares_each_step_with_the_same_step_of_the_group_episodes_still_running(tmp_path, monkeypatch):
    # gamma = 1 makes CartPole's return from step t the steps left, T_i - t: at step t the
    # advantage of episode i is (T_i - mean T_j) / (std T_j + eps) over the episodes j of its group
    # with T_j > t, and 0 once it alone is left.
    batch, adv = one_update_advantages(tmp_path, monkeypatch, num_generations=3, num_groups=2, return_type="reward_to_go", gamma=1.0)
    lengths = batch.lengths.tolist()
    assert len(set(lengths[:3])) == 3, "the check below wants a group whose episodes differ in length"
    expected = []
    for k, n in enumerate(lengths):
        group = lengths[k // 3 * 3 : k // 3 * 3 + 3]
        for t in range(n):
            running = [m for m in group if m > t]
            mean = sum(running) / len(running)
            std = (sum((m - mean) ** 2 for m in running) / len(running)) ** 0.5
            expected.append(0.0 if len(running) == 1 else (n - mean) / (std + 1e-4))
    assert adv.tolist() == pytest.approx(expected, rel=1e-5, abs=1e-6)


# ---------------------------------------------------------------- runs, outputs, determinism


def test_run_writes_the_documented_metrics_summary_and_plot(tmp_path):
    trainer, summary = run(tmp_path, total_timesteps=600, num_generations=4)
    rows = read_jsonl(trainer.output_dir / "metrics.jsonl")
    for key in ("env_steps", "episodic_return", "episode_length", "sps", "approx_kl", "clip_fraction", "policy_loss", "entropy"):
        assert key in rows[0], key
    for key in ("env_steps", "final_return_mean", "env_steps_to_threshold", "sps", "wall_seconds"):
        assert key in summary, key
    assert summary["return_threshold"] == 475.0 and summary["env_steps"] >= 600
    assert (trainer.output_dir / "learning_curve.png").stat().st_size > 0
    assert json.loads((trainer.output_dir / "summary.json").read_text())["env_steps"] == summary["env_steps"]


def _comparable(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in ("sps", "wall_seconds")} for r in rows]


@pytest.mark.parametrize(("algo", "return_type"), [("grpo", "episode"), ("grpo", "reward_to_go"), ("ppo", "episode"), ("hybrid_grpo", "episode")])
def test_same_seed_gives_identical_metrics(tmp_path, algo, return_type):
    kwargs = dict(algo=algo, return_type=return_type, total_timesteps=700, num_generations=4, num_envs=2, num_steps=64, seed=5)
    a, _ = run(tmp_path, "a", **kwargs)
    b, _ = run(tmp_path, "b", **kwargs)
    c, _ = run(tmp_path, "c", **{**kwargs, "seed": 6})
    rows_a, rows_b = (_comparable(read_jsonl(t.output_dir / "metrics.jsonl")) for t in (a, b))
    assert rows_a == rows_b
    assert rows_a != _comparable(read_jsonl(c.output_dir / "metrics.jsonl"))


@pytest.mark.parametrize("baseline", ["ema", "gaussian", "none"])
def test_study_baselines_run(tmp_path, baseline):
    _, summary = run(tmp_path, baseline=baseline, scale_rewards="batch", total_timesteps=400, num_generations=4)
    assert summary["episodes"] >= 4


def test_continuous_actions_train_with_a_gaussian_policy(tmp_path):
    trainer, summary = run(tmp_path, env_id="Pendulum-v1", total_timesteps=800, num_generations=2, normalize_observation=True)
    assert not trainer.policy.discrete and summary["episodes"] == 4  # Pendulum episodes are 200 steps
    assert summary["return_threshold"] is None and summary["env_steps_to_threshold"] is None


def test_return_tracker_needs_a_full_window_and_records_the_first_crossing():
    tracker = ReturnTracker(threshold=10.0, window=3)
    for step, ret in [(5, 20.0), (9, 20.0), (12, 0.0), (20, 20.0), (30, 20.0), (31, 0.0)]:
        tracker.add(step, ret, 1)
    # windows: [20,20,0]=13.3 at step 12 is the first full one and already >= 10
    assert tracker.steps_to_threshold == 12
    assert tracker.recent_mean == pytest.approx(40 / 3)


def test_default_preset_solves_cartpole(tmp_path):
    """The sanity check of the whole mode: GRPO with the default preset reaches 475 on CartPole-v1 (seed 0)."""
    _, summary = run(tmp_path)
    assert summary["env_steps_to_threshold"] is not None and summary["final_return_mean"] >= 400


def test_reward_to_go_preset_solves_cartpole(tmp_path):
    """configs/classic/cartpole_reward_to_go.yaml reaches 475 on CartPole-v1 (seed 0), as the benchmark's headline GRPO arm."""
    cfg = parse_args(ClassicConfig, ["--config", str(PRESETS / "cartpole_reward_to_go.yaml"), "--output_dir", str(tmp_path / "r"),
                                     "--progress", "false"], "grpo-lm classic", "")
    summary = ClassicTrainer(cfg, log=lambda *_: None).train()
    assert summary["env_steps_to_threshold"] is not None and summary["final_return_mean"] >= 400


# ---------------------------------------------------------------- bad input


@pytest.mark.parametrize(("argv", "message"), [
    (["--env_id", "CartPol-v1"], "env_id: gymnasium has no environment 'CartPol-v1'; did you mean 'CartPole-v1'"),
    (["--num_generations", "1"], "num_generations: a group needs at least 2 episodes"),
    (["--baseline", "ema"], "baseline: 'ema' does not centre each group"),
    (["--gamma", "1.5"], "gamma: must be in [0, 1]"),
    (["--algo", "a2c"], "algo: must be one of grpo, ppo, hybrid_grpo"),
    (["--algo", "ppo", "--return_type", "reward_to_go"], "return_type: reward_to_go is an advantage of algo grpo"),
    (["--return_type", "reward_to_go", "--baseline", "none", "--scale_rewards", "none"], "return_type: reward_to_go compares each step"),
    (["--env_id", "Blackjack-v1"], "observation space; classic mode needs Box observations"),
])
def test_bad_input_is_one_line_with_exit_2(tmp_path, capsys, argv, message):
    assert main(["classic", "--output_dir", str(tmp_path / "out"), "--progress", "false", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err, err


def test_an_existing_run_is_refused_and_left_untouched(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "summary.json").write_text("{}")
    with pytest.raises(ConfigError, match="already holds a run"):
        ClassicTrainer(ClassicConfig(output_dir=str(out), progress=False))
    assert (out / "summary.json").read_text() == "{}"


@pytest.mark.parametrize("preset", sorted(PRESETS.glob("*.yaml")), ids=lambda p: p.name)
def test_every_classic_preset_parses(preset):
    cfg = parse_args(ClassicConfig, ["--config", str(preset)], "grpo-lm classic", "")
    assert cfg.env_id in preset.read_text()


def test_the_cartpole_preset_file_is_the_commands_defaults():
    preset = parse_args(ClassicConfig, ["--config", str(PRESETS / "cartpole.yaml")], "grpo-lm classic", "")
    assert preset == ClassicConfig()


def test_bench_classic_medians_count_a_seed_that_never_reached_as_the_slowest():
    import sys

    sys.path.insert(0, str(Path(__file__).parent.parent / "scripts"))
    import bench_classic

    def runs(*steps):
        return [{"seed": i, "env_steps_to_threshold": s, "final_return_mean": 0.0, "sps": 1.0, "wall_seconds": 1.0} for i, s in enumerate(steps)]

    assert bench_classic.summarise(runs(30, None, 10))["median_env_steps_to_threshold"] == 30  # of 10, 30, never
    assert bench_classic.summarise(runs(30, None, 10, 20))["median_env_steps_to_threshold"] == 25
    assert bench_classic.summarise(runs(None, None, 10))["median_env_steps_to_threshold"] is None
    assert bench_classic.summarise(runs(None, None, 10))["reached"] == "1/3"


@pytest.mark.slow
def test_bench_classic_script_runs(tmp_path):
    """A smoke run of scripts/bench_classic.py (needs the bench extra): every arm runs and the JSON has the documented keys."""
    pytest.importorskip("stable_baselines3")
    import subprocess
    import sys

    root = Path(__file__).parent.parent
    subprocess.run([sys.executable, "scripts/bench_classic.py", "--seeds", "0", "--sb3_timesteps", "2000", "--runs", str(tmp_path / "runs"),
                    "--out", str(tmp_path), "--extra_flags", "--total_timesteps", "2000"], cwd=root, check=True, capture_output=True)
    result = json.loads((tmp_path / "classic.json").read_text())
    for arm in ("ours_grpo", "ours_grpo_episode", "ours_ppo", "sb3_ppo"):
        assert {"median_env_steps_to_threshold", "sps"} <= set(result[arm])
    assert (tmp_path / "classic.png").stat().st_size > 0
