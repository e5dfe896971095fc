"""Collecting experience from gymnasium environments: whole episodes for GRPO, fixed rollouts for PPO.

Both collectors keep a list of plain ``gymnasium.Env`` instances and batch the policy over them,
rather than wrapping them in ``gymnasium.vector.SyncVectorEnv``. The reason is episode
boundaries. GRPO needs exactly one complete episode from each environment per update; a vector
env's autoreset would either start a new episode in an environment that finished early (steps we
would have to throw away) or, with autoreset disabled, keep stepping it past its end. Here a
finished environment is simply left out of the next policy call, and every environment step that
is counted is one that trains.

* :class:`EpisodeCollector` resets all ``num_groups * G`` environments at the start of each update,
  with reset seeds drawn from the run's seed. ``group_by="start_state"`` gives the G environments
  of a group one shared seed, so the group shares its start state (and, for environments whose
  dynamics use their RNG, the same noise stream); ``"batch"`` gives each its own.
* :class:`StepCollector` is PPO's rollout: E environments stepped ``num_steps`` times, an episode
  that ends being reset at once (gymnasium's same-step autoreset), with the final observation kept
  so a truncated episode can be bootstrapped.

Both can be checkpointed as tensors and plain values (``state_dict``), so that ``--resume``
continues exactly. For the episode collector that is little: its environments are reset from
seeds at every update, so only the seed stream and the observation-normalisation statistics carry
over. PPO's environments are mid-episode between updates, and a gymnasium environment has no
portable state to save, so the step collector keeps, per environment, how its current episode
began (the reset seed, or the state of the environment's RNG that a seedless reset drew from) and
the actions taken since. Resume replays them: a gymnasium environment is a function of its seeded
RNG and the actions it is given, so the replay lands on the state the run was in, which is checked
against the saved observation.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from grpo_lm.classic.policy import Policy
from grpo_lm.errors import ConfigError


def make_env(env_id: str, *, normalize_observation: bool = False) -> object:
    """``gymnasium.make(env_id)`` with float32 observations, clipped Box actions, optional obs normalisation."""
    import gymnasium as gym

    try:
        env = gym.make(env_id)
    except gym.error.DependencyNotInstalled as exc:
        reason = str(exc).splitlines()[0]
        raise ConfigError(f"env_id: '{env_id}' needs an extra dependency ({reason}); for MuJoCo: pip install 'grpo-lm[mujoco]'") from None
    if not isinstance(env.observation_space, gym.spaces.Box):
        raise ConfigError(f"env_id: '{env_id}' has a {type(env.observation_space).__name__} observation space; classic mode needs Box observations")
    if not isinstance(env.action_space, (gym.spaces.Discrete, gym.spaces.Box)):
        raise ConfigError(f"env_id: '{env_id}' has a {type(env.action_space).__name__} action space; classic mode takes Discrete or Box")
    env = gym.wrappers.DtypeObservation(env, np.float32)
    if isinstance(env.action_space, gym.spaces.Box):
        # The Gaussian policy is unbounded; the environment gets the action clipped to its bounds,
        # while the log-prob is that of the unclipped sample (as CleanRL).
        env = gym.wrappers.ClipAction(env)
    if normalize_observation:
        env = gym.wrappers.NormalizeObservation(env)
        env = gym.wrappers.TransformObservation(env, lambda o: np.clip(o, -10.0, 10.0).astype(np.float32), env.observation_space)
    return env


def _to_env_action(action: np.ndarray, discrete: bool) -> int | np.ndarray:
    return int(action) if discrete else action.astype(np.float32)


def _obs_normalizer(env: Any) -> Any:
    """The environment's ``NormalizeObservation`` wrapper, or None."""
    import gymnasium as gym

    while isinstance(env, gym.Wrapper):
        if isinstance(env, gym.wrappers.NormalizeObservation):
            return env
        env = env.env
    return None


def obs_stats(env: Any) -> dict[str, Any] | None:
    """The running observation mean, variance and count of ``env`` (None without normalisation), as tensors."""
    norm = _obs_normalizer(env)
    if norm is None:
        return None
    rms = norm.obs_rms
    return {"mean": torch.from_numpy(np.array(rms.mean)), "var": torch.from_numpy(np.array(rms.var)), "count": float(rms.count)}


def set_obs_stats(env: Any, stats: dict[str, Any] | None) -> None:
    """Put back what :func:`obs_stats` returned."""
    norm = _obs_normalizer(env)
    if norm is not None and stats is not None:
        norm.obs_rms.mean, norm.obs_rms.var, norm.obs_rms.count = stats["mean"].numpy().copy(), stats["var"].numpy().copy(), stats["count"]


@dataclass
class EpisodeBatch:
    """One update's complete episodes, steps stored episode after episode (S steps in all).

    Episode k is steps ``[starts[k], starts[k] + lengths[k])``; episodes ``[g*G, (g+1)*G)`` form group g.
    """

    obs: torch.Tensor  # [S, obs_dim]
    actions: torch.Tensor  # [S] (Discrete) or [S, action_dim] (Box)
    logp: torch.Tensor  # [S] log-prob of each action under the policy that took it
    rewards: torch.Tensor  # [S]
    lengths: torch.Tensor  # [E] steps per episode
    terminated: torch.Tensor  # [E] bool: ended in a terminal state (False: truncated by a time limit)
    final_obs: torch.Tensor  # [E, obs_dim] the observation after the last step
    end_steps: list[int]  # [E] env steps into this update at which each episode ended

    @property
    def starts(self) -> torch.Tensor:
        return torch.cumsum(self.lengths, 0) - self.lengths

    @property
    def episode_index(self) -> torch.Tensor:
        """[S] the episode each step belongs to."""
        return torch.repeat_interleave(torch.arange(self.lengths.numel()), self.lengths)

    def episode_rewards(self, k: int) -> torch.Tensor:
        start = int(self.starts[k])
        return self.rewards[start : start + int(self.lengths[k])]


class EpisodeCollector:
    """Runs ``num_groups * group_size`` environments for one complete episode each, per call."""

    def __init__(self, env_id: str, *, group_size: int, num_groups: int, group_by: str, seed: int, normalize_observation: bool = False):
        self.envs = [make_env(env_id, normalize_observation=normalize_observation) for _ in range(group_size * num_groups)]
        self.group_size, self.num_groups, self.group_by = group_size, num_groups, group_by
        self.seed_rng = np.random.default_rng(seed)
        first = self.envs[0]
        self.observation_space, self.action_space = first.observation_space, first.action_space

    def reset_seeds(self) -> list[int]:
        """Seeds for this update's resets: one per group repeated G times, or one per environment."""
        if self.group_by == "start_state":
            group_seeds = self.seed_rng.integers(0, 2**31 - 1, size=self.num_groups)
            return [int(s) for s in np.repeat(group_seeds, self.group_size)]
        return [int(s) for s in self.seed_rng.integers(0, 2**31 - 1, size=len(self.envs))]

    def state_dict(self) -> dict[str, Any]:
        """What carries over from one update to the next: the reset-seed stream and the observation statistics."""
        return {"seed_rng": self.seed_rng.bit_generator.state, "obs_stats": [obs_stats(env) for env in self.envs]}

    def load_state_dict(self, state: dict[str, Any]) -> list[int]:
        """Restore :meth:`state_dict`; returns the environments that could not be restored exactly (none, here)."""
        self.seed_rng.bit_generator.state = state["seed_rng"]
        for env, stats in zip(self.envs, state["obs_stats"]):
            set_obs_stats(env, stats)
        return []

    def collect(self, policy: Policy, generator: torch.Generator | None = None) -> EpisodeBatch:
        n = len(self.envs)
        obs = np.stack([env.reset(seed=s)[0] for env, s in zip(self.envs, self.reset_seeds())]).astype(np.float32)  # [E, obs_dim]
        steps: list[list[tuple[np.ndarray, np.ndarray, float, float]]] = [[] for _ in range(n)]
        final_obs = np.zeros_like(obs)
        terminated = np.zeros(n, dtype=bool)
        end_steps = [0] * n
        active = list(range(n))
        counted = 0
        while active:
            with torch.no_grad():
                actions, logps = policy.sample(torch.from_numpy(obs[active]), generator)
            actions_np, logps_np = actions.numpy(), logps.numpy()
            still = []
            for j, i in enumerate(active):
                next_obs, reward, term, trunc, _ = self.envs[i].step(_to_env_action(actions_np[j], policy.discrete))
                steps[i].append((obs[i].copy(), actions_np[j], float(logps_np[j]), float(reward)))
                counted += 1
                if term or trunc:
                    final_obs[i], terminated[i], end_steps[i] = next_obs, bool(term), counted
                else:
                    obs[i] = next_obs
                    still.append(i)
            active = still
        flat = [s for episode in steps for s in episode]
        return EpisodeBatch(
            obs=torch.from_numpy(np.stack([s[0] for s in flat])),
            actions=torch.from_numpy(np.stack([s[1] for s in flat])),
            logp=torch.tensor([s[2] for s in flat], dtype=torch.float32),
            rewards=torch.tensor([s[3] for s in flat], dtype=torch.float32),
            lengths=torch.tensor([len(e) for e in steps]),
            terminated=torch.from_numpy(terminated),
            final_obs=torch.from_numpy(final_obs),
            end_steps=end_steps,
        )

    def close(self) -> None:
        for env in self.envs:
            env.close()


@dataclass
class Rollout:
    """PPO's [T, E] rollout."""

    obs: torch.Tensor  # [T, E, obs_dim]
    actions: torch.Tensor  # [T, E] or [T, E, action_dim]
    logp: torch.Tensor  # [T, E]
    rewards: torch.Tensor  # [T, E]
    next_obs: torch.Tensor  # [T, E, obs_dim] s_{t+1} of the step's own episode (the final obs at an episode's end)
    terminated: torch.Tensor  # [T, E] float, 1 where s_{t+1} is terminal
    episode_end: torch.Tensor  # [T, E] float, 1 where the episode ended (terminated or truncated)
    finished: list[tuple[float, int, int]] = field(default_factory=list)  # (return, length, env steps into the rollout) per finished episode


class StepCollector:
    """E environments stepped ``num_steps`` times per call, resetting each episode as it ends."""

    def __init__(self, env_id: str, *, num_envs: int, seed: int, normalize_observation: bool = False):
        self.envs = [make_env(env_id, normalize_observation=normalize_observation) for _ in range(num_envs)]
        first = self.envs[0]
        self.observation_space, self.action_space = first.observation_space, first.action_space
        self.obs = np.stack([env.reset(seed=seed + i)[0] for i, env in enumerate(self.envs)]).astype(np.float32)
        self.running_return = np.zeros(num_envs)
        self.running_length = np.zeros(num_envs, dtype=int)
        # For resume, per environment: how its current episode began (a reset seed, or the state of
        # its RNG just before a seedless reset) and the actions it has been given since.
        self.episode_start: list[int | dict[str, Any]] = [seed + i for i in range(num_envs)]
        self.episode_actions: list[list[int | np.ndarray]] = [[] for _ in range(num_envs)]

    def collect(self, policy: Policy, num_steps: int, generator: torch.Generator | None = None) -> Rollout:
        n = len(self.envs)
        obs_buf, next_buf = np.zeros((num_steps, *self.obs.shape), np.float32), np.zeros((num_steps, *self.obs.shape), np.float32)
        rewards, term_buf, end_buf = np.zeros((num_steps, n), np.float32), np.zeros((num_steps, n), np.float32), np.zeros((num_steps, n), np.float32)
        actions_list, logp_list = [], []
        finished: list[tuple[float, int, int]] = []
        for t in range(num_steps):
            obs_buf[t] = self.obs
            with torch.no_grad():
                actions, logps = policy.sample(torch.from_numpy(self.obs), generator)
            actions_np = actions.numpy()
            actions_list.append(actions)
            logp_list.append(logps)
            for i, env in enumerate(self.envs):
                action = _to_env_action(actions_np[i], policy.discrete)
                next_obs, reward, term, trunc, _ = env.step(action)
                self.episode_actions[i].append(action)
                rewards[t, i], next_buf[t, i] = reward, next_obs
                self.running_return[i] += reward
                self.running_length[i] += 1
                if term or trunc:
                    term_buf[t, i], end_buf[t, i] = float(term), 1.0
                    finished.append((float(self.running_return[i]), int(self.running_length[i]), t * n + i + 1))
                    self.running_return[i], self.running_length[i] = 0.0, 0
                    self.episode_start[i], self.episode_actions[i] = env.unwrapped.np_random.bit_generator.state, []
                    next_obs, _ = env.reset()
                self.obs[i] = next_obs
        return Rollout(
            obs=torch.from_numpy(obs_buf), actions=torch.stack(actions_list), logp=torch.stack(logp_list),
            rewards=torch.from_numpy(rewards), next_obs=torch.from_numpy(next_buf),
            terminated=torch.from_numpy(term_buf), episode_end=torch.from_numpy(end_buf), finished=finished,
        )

    def state_dict(self) -> dict[str, Any]:
        """The rollout's position: observations, running episode returns, and what replays each environment's episode."""
        return {"obs": torch.from_numpy(self.obs.copy()), "running_return": torch.from_numpy(self.running_return.copy()),
                "running_length": torch.from_numpy(self.running_length.copy()), "episode_start": list(self.episode_start),
                "episode_actions": [torch.from_numpy(np.array(actions)) for actions in self.episode_actions],
                "obs_stats": [obs_stats(env) for env in self.envs]}

    def load_state_dict(self, state: dict[str, Any]) -> list[int]:
        """Replay each environment's current episode to the saved state; returns those the replay did not reproduce.

        During the replay the observation statistics are frozen at their saved values, so the
        replay's last observation must equal the saved one bit for bit. An environment that does
        not (its dynamics draw on something other than its own seeded RNG) goes on from where the
        replay left it, and the caller says so.
        """
        import gymnasium as gym

        discrete = isinstance(self.action_space, gym.spaces.Discrete)
        self.running_return, self.running_length = state["running_return"].numpy().copy(), state["running_length"].numpy().copy()
        mismatched = []
        for i, env in enumerate(self.envs):
            start, actions, stats = state["episode_start"][i], state["episode_actions"][i], state["obs_stats"][i]
            set_obs_stats(env, stats)
            norm = _obs_normalizer(env)
            if norm is not None:
                norm.update_running_mean = False
            if isinstance(start, int):
                obs, _ = env.reset(seed=start)
            else:
                env.unwrapped.np_random.bit_generator.state = start
                obs, _ = env.reset()
            self.episode_actions[i] = [_to_env_action(a, discrete) for a in actions.numpy()]
            for action in self.episode_actions[i]:
                obs, *_ = env.step(action)
            if norm is not None:
                norm.update_running_mean = True
            self.episode_start[i] = start
            if np.array_equal(obs, state["obs"][i].numpy()):
                self.obs[i] = state["obs"][i].numpy()
            else:
                self.obs[i] = obs
                mismatched.append(i)
        return mismatched

    def close(self) -> None:
        for env in self.envs:
            env.close()
