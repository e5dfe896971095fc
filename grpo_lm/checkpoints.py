"""Crash-safe checkpoints: written under a temporary name, fsynced, then renamed into place.

A checkpoint directory ``checkpoint-<step>/`` holds ``trainer_state.pt`` (optimizer, scheduler,
step, counters and the Python, NumPy and torch RNG states) and, in LM mode, ``model/``
(``save_pretrained`` output, with the tokenizer; under LoRA that is peft's, the adapter alone,
since the frozen base weights never change). Classic-control mode's networks are small, so
its checkpoint is ``trainer_state.pt`` alone, weights included. A kill at
any instant leaves either the previous complete checkpoint or the new one, never a torn one,
because the rename is atomic and a directory is only renamed once everything in it is on disk.

``trainer_state.pt`` holds only tensors and plain Python values (the NumPy RNG state is stored as
a list of ints, not an array), so it is read with ``torch.load(weights_only=True)``: a checkpoint
someone else put in an output directory cannot run code when it is resumed.

SIGINT and SIGTERM become a request to checkpoint at the next step boundary (:class:`StopSignals`),
so stopping a run loses at most the step in progress and ``--resume`` continues from there.
"""

from __future__ import annotations

import os
import pickle
import random
import re
import shutil
import signal
import threading
from collections.abc import Callable
from pathlib import Path
from types import FrameType, TracebackType
from typing import Any

import numpy as np
import torch

from grpo_lm.errors import ConfigError

CHECKPOINT_RE = re.compile(r"^checkpoint-(\d+)$")


def rng_state() -> dict[str, Any]:
    """Every global RNG the run draws from, as tensors and plain values that a weights-only load accepts."""
    algorithm, keys, pos, has_gauss, cached_gaussian = np.random.get_state(legacy=True)
    return {"python": random.getstate(),
            "numpy": {"algorithm": algorithm, "keys": keys.tolist(), "pos": int(pos), "has_gauss": int(has_gauss),
                      "cached_gaussian": float(cached_gaussian)},
            "torch": torch.get_rng_state(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None}


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what :func:`rng_state` returned, so the resumed run draws the numbers the original would have."""
    random.setstate(state["python"])
    n = state["numpy"]
    np.random.set_state((n["algorithm"], np.asarray(n["keys"], dtype=np.uint32), n["pos"], n["has_gauss"], n["cached_gaussian"]))
    torch.set_rng_state(state["torch"])
    if state.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _fsync_tree(root: Path) -> None:
    for p in sorted(root.rglob("*")):
        if p.is_file():
            with p.open("rb") as f:
                os.fsync(f.fileno())


def save_checkpoint(output_dir: Path, step: int, model: Any, tokenizer: Any, state: dict[str, Any], keep: int) -> Path:
    """Write ``checkpoint-<step>`` with ``model/`` beside the trainer state, atomically; keep the newest ``keep`` (0 keeps all)."""
    def write_model(tmp: Path) -> None:
        model.save_pretrained(tmp / "model")
        tokenizer.save_pretrained(tmp / "model")

    return write_checkpoint(output_dir, step, state, keep, write_files=write_model)


def write_checkpoint(output_dir: Path, step: int, state: dict[str, Any], keep: int,
                     write_files: Callable[[Path], None] | None = None) -> Path:
    """Write ``checkpoint-<step>`` atomically and keep only the newest ``keep`` (0 keeps all).

    It holds whatever ``write_files`` puts in the temporary directory it is given, and
    ``trainer_state.pt``: ``state`` (tensors and plain values only, so that it loads with
    ``weights_only=True``) plus every global RNG state.
    """
    final = output_dir / f"checkpoint-{step}"
    tmp = output_dir / f".checkpoint-{step}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    if write_files is not None:
        write_files(tmp)
    torch.save({**state, "rng": rng_state()}, tmp / "trainer_state.pt")
    _fsync_tree(tmp)
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    if keep > 0:
        for old in list_checkpoints(output_dir)[:-keep]:
            shutil.rmtree(old, ignore_errors=True)
    return final


def list_checkpoints(output_dir: Path) -> list[Path]:
    """Complete checkpoints in ``output_dir``, oldest first."""
    if not output_dir.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in output_dir.iterdir() if (m := CHECKPOINT_RE.match(p.name)) and (p / "trainer_state.pt").is_file()]
    return [p for _, p in sorted(found)]


def last_checkpoint_note(output_dir: Path) -> str:
    """Where a run that stops on an error can be resumed from, for its message."""
    kept = list_checkpoints(output_dir)
    return f"{kept[-1]} is intact" if kept else "no checkpoint had been written yet"


def load_trainer_state(checkpoint: Path) -> dict[str, Any]:
    """Read ``trainer_state.pt`` with ``weights_only=True``; a file that needs more is refused, not run."""
    path = checkpoint / "trainer_state.pt"
    try:
        return torch.load(path, weights_only=True)
    except pickle.UnpicklingError:
        raise ConfigError(f"resume: '{path}' holds objects other than tensors and plain values, so it is not loaded "
                          "(an older or altered checkpoint); delete that checkpoint to resume from the one before, or use --overwrite") from None


class StopSignals:
    """Within ``with``, SIGINT and SIGTERM set :attr:`requested` instead of stopping the process.

    A training loop polls it at each step boundary, saves a checkpoint and stops, so Ctrl-C or a
    scheduler's SIGTERM costs at most the step in progress. The first signal puts the previous
    handlers back, so a second one stops at once, without a checkpoint (the last complete one
    stays loadable). A signal the parent process ignores (SIG_IGN) stays ignored, and outside the
    main thread, where Python cannot install handlers, nothing changes.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, unit: str = "step") -> None:
        """``unit`` names the loop's boundary in the message printed when a signal arrives (LM steps, classic updates)."""
        self.unit = unit
        self.requested: int | None = None
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            for signum in self.SIGNALS:
                if signal.getsignal(signum) is not signal.SIG_IGN:
                    self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self._restore()

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        self.requested = signum
        self._restore()
        # os.write, not print: the handler may run in the middle of a print to the same stream.
        os.write(2, f"\n{signal.Signals(signum).name} received: saving a checkpoint when this {self.unit} ends "
                    "(send it again to stop at once, without one)\n".encode())

    def _restore(self) -> None:
        for signum, handler in self._previous.items():
            # None: the handler was not installed from Python; the default is the closest equivalent.
            signal.signal(signum, handler if handler is not None else signal.SIG_DFL)
        self._previous = {}


def check_run_dir(out: Path, *, markers: tuple[str, ...], resume: bool, overwrite: bool) -> None:
    """Refuse ``out``, leaving it untouched, when it holds a run (one of ``markers`` or a checkpoint) and
    neither resume nor overwrite was asked for, or when resume was asked for and there is no checkpoint."""
    if resume and not list_checkpoints(out):
        raise ConfigError(f"resume: '{out}' has no checkpoint to resume from; drop --resume to start a new run")
    holds_run = out.is_dir() and (any((out / m).exists() for m in markers) or bool(list_checkpoints(out)))
    if holds_run and not resume and not overwrite:
        raise ConfigError(f"output_dir: '{out}' already holds a run; pass --resume to continue it or --overwrite to replace it")


def prepare_run_dir(out: Path, *, own: tuple[str, ...], overwrite: bool) -> None:
    """Create ``out``; with overwrite, first delete the run's ``own`` files and its checkpoints, and nothing else."""
    if overwrite and out.is_dir():
        for item in out.iterdir():
            if item.name in own or item.name.startswith(("checkpoint-", ".checkpoint-")):
                shutil.rmtree(item) if item.is_dir() else item.unlink()
    out.mkdir(parents=True, exist_ok=True)
