"""What a classic-control run reports: its finished episodes (:class:`ReturnTracker`, the mean of the last
:data:`RETURN_WINDOW` returns and when it first reached the environment's threshold) and its learning curve."""

from __future__ import annotations

from collections import deque
from pathlib import Path
from typing import Any

from grpo_lm.outputs import moving_average

RETURN_WINDOW = 20
"""Episodes in the running mean that the threshold, the summary and the plot use."""


class ReturnTracker:
    """Finished episodes in order, the mean of the last 20, and when it first reached the threshold."""

    def __init__(self, threshold: float | None, window: int = RETURN_WINDOW):
        self.threshold, self.window = threshold, window
        self.recent: deque[float] = deque(maxlen=window)
        self.history: list[tuple[int, float, int]] = []  # (env step at its end, return, length)
        self.steps_to_threshold: int | None = None

    def add(self, env_step: int, episode_return: float, length: int) -> None:
        self.history.append((env_step, episode_return, length))
        self.recent.append(episode_return)
        if (self.steps_to_threshold is None and self.threshold is not None and len(self.recent) == self.window
                and sum(self.recent) / self.window >= self.threshold):
            self.steps_to_threshold = env_step

    @property
    def recent_mean(self) -> float:
        return sum(self.recent) / len(self.recent) if self.recent else float("nan")

    def state_dict(self) -> dict[str, Any]:
        """Every finished episode so far (the learning curve and the summary are drawn from all of them)."""
        return {"history": list(self.history), "steps_to_threshold": self.steps_to_threshold}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`; the window of recent returns is the tail of the history."""
        self.history = [(int(s), float(r), int(n)) for s, r, n in state["history"]]
        self.recent = deque((r for _, r, _ in self.history[-self.window:]), maxlen=self.window)
        self.steps_to_threshold = state["steps_to_threshold"]


def plot_learning_curve(rows: list[dict[str, Any]], episodes: list[tuple[int, float, int]], path: Path, *,
                        threshold: float | None, title: str) -> None:
    """Episode returns against env steps (each episode, and the mean of the last 20), beside the update's approx KL."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_r, ax_k) = plt.subplots(1, 2, figsize=(10, 3.8))
    if episodes:
        steps = [s for s, _, _ in episodes]
        returns = [r for _, r, _ in episodes]
        ax_r.plot(steps, returns, ".", ms=2, alpha=0.25, color="tab:blue", label="episode return")
        ax_r.plot(steps, moving_average(returns, RETURN_WINDOW), lw=1.8, color="tab:blue", label=f"mean of last {RETURN_WINDOW}")
    if threshold is not None:
        ax_r.axhline(threshold, ls="--", color="tab:red", lw=1, label=f"threshold {threshold:g}")
    ax_r.set_xlabel("environment steps")
    ax_r.set_title("return")
    ax_r.legend(loc="lower right", fontsize=8)
    ax_k.plot([r["env_steps"] for r in rows], [r.get("approx_kl") for r in rows], lw=1, color="tab:purple")
    ax_k.set_xlabel("environment steps")
    ax_k.set_title("approx KL per update")
    ax_k.grid(alpha=0.3)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
