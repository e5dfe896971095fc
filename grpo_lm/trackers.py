"""``report_to``: the trackers that LM and classic mode send their metrics rows and completions to.

Each tracker is its library called directly, not accelerate's wrapper: classic mode has no
Accelerator, and accelerate only warns when a tracker's package is missing, then trains untracked.
Here :func:`check_tracker` refuses that before the run directory is touched, and
:func:`start_tracker` gives one object with three calls, the same in both modes:

* ``log(row, step)``: the numbers of one metrics.jsonl row (see :func:`scalars` for what is left out);
* ``log_completions(rows, step)``: completions.jsonl's rows of that step as one table, as TRL
  logs its ``completions`` table: a ``wandb.Table`` or ``trackio.Table``, and for TensorBoard a
  markdown table in a text summary (the text dashboard renders it);
* ``finish()``: close the run.

Where each one writes:

* ``tensorboard``: ``output_dir/tensorboard`` (``tensorboard --logdir output_dir``). A resumed
  run purges the events from the resumed step on, so the curves have no doubled steps;
* ``wandb``: ``output_dir/wandb``, in offline mode unless ``WANDB_MODE`` is set, when wandb's own mode
  applies (``wandb sync output_dir/wandb/offline-run-*`` uploads an offline run later). A run that
  wandb cannot start (``WANDB_MODE=online`` without a login) is a one-line ConfigError;
* ``trackio``: trackio's own local store, ``TRACKIO_DIR`` (default ``~/.cache/huggingface/trackio``),
  so that ``trackio show`` compares runs; a resumed run continues the trackio run of the same name.

The project is ``grpo-lm`` (``WANDB_PROJECT`` or ``TRACKIO_PROJECT`` overrides it) and the run's
name is the output directory's. Only the main process logs: the others get the ``none`` tracker.
"""

from __future__ import annotations

import html
import importlib.util
import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from grpo_lm.errors import ConfigError

TRACKER_PACKAGES = {"tensorboard": "tensorboard", "wandb": "wandb", "trackio": "trackio"}
"""The package each report_to tracker needs."""
TRACKER_DIRS = ("tensorboard", "wandb")
"""What trackers write inside output_dir: the run's own files, which --overwrite replaces."""
PROJECT = "grpo-lm"


def check_tracker(report_to: str) -> None:
    """Refuse an unknown tracker, or one whose package is not installed, before anything is written."""
    if report_to != "none" and report_to not in TRACKER_PACKAGES:
        raise ConfigError(f"report_to: unknown tracker '{report_to}'; choose none, {', '.join(TRACKER_PACKAGES)}")
    package = TRACKER_PACKAGES.get(report_to)
    if package is not None and importlib.util.find_spec(package) is None:
        raise ConfigError(f"report_to: {report_to} needs the '{package}' package, which is not installed; "
                          f"pip install {package}, or set report_to: none")


def start_tracker(report_to: str, output_dir: Path, config: Mapping[str, Any], *, resume_step: int | None = None,
                  name: str | None = None) -> Tracker:
    """Start ``report_to``'s run for ``output_dir`` with ``config`` as its hyperparameters.

    ``resume_step`` is the last step a resumed run had done (None for a new run): steps after it are logged again. ``name`` is
    the wandb or trackio run's name (TRL's ``run_name``); None names it after ``output_dir``.
    """
    check_tracker(report_to)
    # A plain JSON copy: the trackers store a config of str, numbers, lists and dicts only.
    plain = json.loads(json.dumps(dict(config), default=str))
    if report_to == "tensorboard":
        return TensorBoardTracker(output_dir, plain, resume_step)
    if report_to == "wandb":
        return WandbTracker(output_dir, plain, name or output_dir.name)
    if report_to == "trackio":
        return TrackioTracker(plain, resume_step, name or output_dir.name)
    return Tracker()


def scalars(row: Mapping[str, Any]) -> dict[str, float]:
    """The numbers of a metrics row: counters and metrics, not None (a metric a step had no value for), text, NaN or inf
    (metrics.jsonl writes those as null too), nor ``step``, which is the tracker's own step (and a key wandb and trackio reserve)."""
    return {k: float(v) for k, v in row.items() if k != "step" and isinstance(v, (int, float)) and math.isfinite(v)}


def table(rows: Sequence[Mapping[str, Any]]) -> tuple[list[str], list[list[Any]]]:
    """Columns and rows of completions.jsonl's rows: every key in first-seen order, conversations as text."""
    columns = list(dict.fromkeys(k for row in rows for k in row))
    return columns, [[as_cell(row.get(k)) for k in columns] for row in rows]


def as_cell(value: Any) -> Any:
    """A table cell: a conversation (a list of messages) becomes 'role: content' lines; other values stay."""
    if isinstance(value, list) and all(isinstance(m, Mapping) and "content" in m for m in value):
        return "\n".join(f"{m.get('role', '')}: {m['content']}" for m in value)
    return value


def markdown_table(columns: list[str], data: list[list[Any]]) -> str:
    """A markdown table for TensorBoard's text dashboard, whose cells are escaped (it renders markdown, then sanitises HTML)."""
    def cell(value: Any) -> str:
        text = "" if value is None else f"{value:.4g}" if isinstance(value, float) else str(value)
        return html.escape(text).replace("|", "\\|").replace("\n", "<br>")

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in data]
    return "\n".join(lines)


class Tracker:
    """``report_to: none``, and what every tracker does: each call does nothing here."""

    def log(self, row: Mapping[str, Any], step: int) -> None:
        """Log the numbers of one metrics row at ``step``."""

    def log_completions(self, rows: Sequence[Mapping[str, Any]], step: int) -> None:
        """Log a step's completion rows as the ``completions`` table."""

    def finish(self) -> None:
        """End the run, flushing what is buffered."""


class TensorBoardTracker(Tracker):
    """Scalars by tag and step, the config as a text summary, completions as a markdown table in the ``completions`` text."""

    def __init__(self, output_dir: Path, config: dict[str, Any], resume_step: int | None):
        from torch.utils.tensorboard import SummaryWriter

        # purge_step drops the events the interrupted run wrote after its checkpoint, which the resumed run writes again.
        self.writer = SummaryWriter(str(output_dir / "tensorboard"), purge_step=None if resume_step is None else resume_step + 1)
        self.writer.add_text("config", "```\n" + json.dumps(config, indent=2) + "\n```", global_step=resume_step or 0)

    def log(self, row: Mapping[str, Any], step: int) -> None:
        for key, value in scalars(row).items():
            self.writer.add_scalar(key, value, global_step=step)
        self.writer.flush()  # a run that stops on an error keeps its curves up to the last row

    def log_completions(self, rows: Sequence[Mapping[str, Any]], step: int) -> None:
        self.writer.add_text("completions", markdown_table(*table(rows)), global_step=step)
        self.writer.flush()

    def finish(self) -> None:
        self.writer.close()


class RunTracker(Tracker):
    """A tracker whose ``run.log`` takes a dict at a step, and whose ``Table(columns, data)`` holds the completions (wandb, trackio)."""

    run: Any
    Table: Any

    def log(self, row: Mapping[str, Any], step: int) -> None:
        self.run.log(scalars(row), step=step)

    def log_completions(self, rows: Sequence[Mapping[str, Any]], step: int) -> None:
        columns, data = table(rows)
        self.run.log({"completions": self.Table(columns=columns, data=data)}, step=step)


class WandbTracker(RunTracker):
    """A wandb run in output_dir/wandb, offline unless WANDB_MODE says otherwise; completions as a ``wandb.Table``."""

    def __init__(self, output_dir: Path, config: dict[str, Any], name: str):
        import wandb

        self.Table = wandb.Table
        # Offline unless the user chose a mode: a run never needs a login or a network, and `wandb sync` uploads it later.
        mode = None if os.environ.get("WANDB_MODE") else "offline"
        try:
            self.run = wandb.init(project=os.environ.get("WANDB_PROJECT") or PROJECT, name=name, dir=str(output_dir),
                                  config=config, mode=mode)
        except wandb.errors.Error as exc:  # WANDB_MODE=online without a login, a server that refuses the run, ...
            reason = " ".join(str(exc).split()).rstrip(".")
            raise ConfigError(f"report_to: wandb could not start its run ({reason}); log in with `wandb login`, or unset WANDB_MODE "
                              "to log offline") from None

    def finish(self) -> None:
        self.run.finish()


class TrackioTracker(RunTracker):
    """A trackio run in trackio's local store (TRACKIO_DIR); completions as a ``trackio.Table``."""

    def __init__(self, config: dict[str, Any], resume_step: int | None, name: str):
        import trackio

        self.trackio, self.Table = trackio, trackio.Table
        self.run = trackio.init(project=os.environ.get("TRACKIO_PROJECT") or PROJECT, name=name, config=config,
                                resume="never" if resume_step is None else "allow")

    def finish(self) -> None:
        self.trackio.finish()  # the module's finish, which also forgets the run: trackio's exit hook would finish it again
