"""What a run writes for people and programs to read: JSONL metrics, JSON summaries, plots."""

from __future__ import annotations

import json
import math
import os
import resource
import secrets
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import torch


def peak_memory_mb(device: torch.device | None = None) -> float:
    """Peak memory in MiB: on CUDA, tensors allocated on ``device`` during the current step; elsewhere, the
    whole process's peak resident set since it started (model, optimizer, libraries, data: everything).

    Torch is imported only for a CUDA device, so a process that has not loaded it can measure itself.
    """
    if device is not None and device.type == "cuda":
        import torch

        return torch.cuda.max_memory_allocated(device) / 2**20
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 2**10  # bytes on macOS, KiB on Linux


def _clean(value: Any) -> Any:
    """JSON has no NaN or inf: write them as null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    return value


def write_json(path: str | Path, data: Any) -> None:
    """Write JSON atomically: a reader never sees half a file.

    The temporary file is created with mode 0o666 less the umask, as ``open()`` creates the run's
    other files (0o644 under the usual umask), not with mkstemp's private 0o600.
    """
    path = Path(path)
    tmp = path.parent / f".{path.name}.{secrets.token_hex(6)}"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    with os.fdopen(fd, "w") as f:
        json.dump(_clean(data), f, indent=2)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class JsonlWriter:
    """Append one JSON object per line, flushed at once so a crash keeps every finished line."""

    def __init__(self, path: str | Path):
        self.path = Path(path)

    def write(self, row: dict[str, Any]) -> None:
        with self.path.open("a") as f:
            f.write(json.dumps(_clean(row)) + "\n")

    def truncate_after(self, step: int, key: str = "step") -> None:
        """Drop rows logged after ``step`` (each row's count is under ``key``): on resume they are produced again."""
        if self.path.is_file():
            rows = [r for r in read_jsonl(self.path) if r.get(key, 0) <= step]
            self.path.write_text("".join(json.dumps(r) + "\n" for r in rows))


def read_jsonl(path: str | Path) -> list[dict[str, Any]]:
    """Every complete line of a JSONL file (a torn last line, from a kill, is skipped)."""
    rows = []
    for line in Path(path).read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def moving_average(values: list[float], window: int = 20) -> list[float]:
    """Trailing mean over up to ``window`` points: batch rewards are too noisy to read raw."""
    out, total = [], 0.0
    for i, v in enumerate(values):
        total += v
        if i >= window:
            total -= values[i - window]
        out.append(total / min(i + 1, window))
    return out


def plot_training_curves(
    rows: Iterable[dict[str, Any]], path: str | Path, *, initial_eval: dict[str, float] | None = None, title: str = "",
    rewards_first: bool = False,
) -> None:
    """Two panels against step: batch reward (smoothed mean) and the held-out scores: accuracy, and each reward function's mean.

    The held-out panel leads with what the run optimises: accuracy first (a built-in task, the default reward), or with
    ``rewards_first`` each of the user's reward functions first and accuracy after. A run without held-out evaluation
    shows each reward function's batch mean there instead."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(rows)
    fig, (ax_r, ax_a) = plt.subplots(1, 2, figsize=(10, 3.8))
    steps = [r["step"] for r in rows if r.get("reward") is not None]
    reward = [r["reward"] for r in rows if r.get("reward") is not None]
    ax_r.plot(steps, reward, lw=0.6, color="tab:blue", alpha=0.3)
    ax_r.plot(steps, moving_average(reward), lw=1.8, color="tab:blue", label="reward (batch mean, smoothed)")
    acc = [(r["step"], r["accuracy"]) for r in rows if r.get("accuracy") is not None]
    if acc:
        acc_steps, acc_values = zip(*acc)
        ax_r.plot(acc_steps, moving_average(list(acc_values)), lw=1.2, ls="--", color="tab:orange", label="sampled accuracy (smoothed)")
    ax_r.set_xlabel("step")
    ax_r.set_title("training batch")
    ax_r.legend(loc="lower right", fontsize=8)
    rewards = sorted({k[len("eval/"):] for r in rows for k in r if k.startswith("eval/rewards/")})
    keys = [*rewards, "accuracy"] if rewards_first else ["accuracy", *rewards]
    held_out = any(k.startswith("eval/") for r in rows for k in r)
    prefix = "eval/" if held_out else ""
    if not held_out:  # no held-out evaluation ran: the training batch's reward means, smoothed
        keys = sorted({k for r in rows for k in r if k.startswith("rewards/") and k.endswith("/mean")})
    within_unit = True
    for key, style in zip(keys, ["-", "--", ":", "-.", "--", ":"] * len(keys)):
        points = [(0, initial_eval[key])] if held_out and initial_eval and initial_eval.get(key) is not None else []
        points += [(r["step"], r[f"{prefix}{key}"]) for r in rows if r.get(f"{prefix}{key}") is not None]
        if points and not held_out:
            points = list(zip([p[0] for p in points], moving_average([p[1] for p in points])))
        if points:
            label = key if key == "accuracy" else key[len("rewards/"):-len("/mean")]
            ax_a.plot(*zip(*points), marker="o", ms=3, ls=style, label=label)
            within_unit = within_unit and all(0 <= v <= 1 for _, v in points)
    if within_unit:
        ax_a.set_ylim(0, 1)
    ax_a.set_xlabel("step")
    ax_a.set_title(("held-out (greedy): " + ("each reward's mean and accuracy" if rewards_first else "accuracy and each reward's mean"))
                   if held_out else "no held-out evaluation: each reward's batch mean (smoothed)")
    if ax_a.lines:
        ax_a.legend(loc="best", fontsize=8)
    ax_a.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
