"""Crash-safe checkpoints: written under a temporary name, fsynced, then renamed into place.

A checkpoint directory ``checkpoint-<step>/`` holds ``trainer_state.pt`` (optimizer, scheduler,
step, counters, the adaptive entropy coefficient, with ``sync_ref_model`` the reference's weights, and the Python, NumPy and
torch RNG states) and, in LM mode, ``model/``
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

The trainers also save the last step, so that ``--resume`` with a larger ``max_steps`` (classic:
``total_timesteps``) trains a finished run further; the learning-rate schedule is then the longer
run's (:func:`load_scheduler_state`).

Every checkpoint ends with ``manifest.json`` (:mod:`grpo_lm.manifests`): the size and SHA-256 of each of its files,
written last. ``--resume`` takes the newest checkpoint that is intact and reads in full (:func:`resume_checkpoint`): its
files as the manifest lists them (checked before anything is loaded, so a byte flipped inside a tensor is found), then
its ``trainer_state.pt`` and, in LM mode, its weights. One that fails (a file missing, truncated or corrupt, as a partial
copy between machines or a bad disk leaves it) is named in a one-line warning and the one before it is taken; when none
is intact the run stops with one line naming each. A checkpoint written before manifests is read unverified.
"""

from __future__ import annotations

import contextlib
import copy
import os
import pickle
import random
import re
import shutil
import signal
import threading
import zipfile
from collections.abc import Callable, Iterator
from pathlib import Path
from types import FrameType, TracebackType
from typing import Any

import numpy as np
import torch

from grpo_lm.errors import ConfigError
from grpo_lm.manifests import MANIFEST, known, mismatch, remember, write_manifest

CHECKPOINT_RE = re.compile(r"^checkpoint-(\d+)$")
FLAGS = {"resume": "--resume", "overwrite": "--overwrite"}
"""How the messages below name the resume and overwrite options: the command line's flags, unless given the Python API's names."""
WITH_MANIFEST = "manifest"
"""The key of ``trainer_state.pt`` that marks a checkpoint written with a manifest, so that one which lost it is not read unverified."""


class UnreadableCheckpoint(Exception):
    """A file of a checkpoint is missing, truncated or corrupt; ``--resume`` falls back to an older checkpoint."""

    def __init__(self, path: Path, problem: str):
        """``problem`` completes the sentence that starts with the file's name, e.g. "is missing"."""
        self.path = path
        super().__init__(f"'{path}' {problem}")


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

    It holds whatever ``write_files`` puts in the temporary directory it is given, ``trainer_state.pt``: ``state``
    (tensors and plain values only, so that it loads with ``weights_only=True``) plus every global RNG state, and, written
    last, ``manifest.json``, which lists them all.
    """
    final = output_dir / f"checkpoint-{step}"
    tmp = output_dir / f".checkpoint-{step}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    if write_files is not None:
        write_files(tmp)
    torch.save({**state, "rng": rng_state(), WITH_MANIFEST: True}, tmp / "trainer_state.pt")
    _fsync_tree(tmp)
    write_manifest(tmp)
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    remember(final, True)
    if keep > 0:
        rotate(output_dir, step, keep)
    return final


def rotate(output_dir: Path, step: int, keep: int) -> None:
    """Keep the newest ``keep`` intact checkpoints up to ``checkpoint-<step>`` (:func:`intact`) and delete the other ones up
    to it, a damaged one whatever its age: it never takes the place of an intact one. The older ones are not checked.

    A later checkpoint is left from before a resume that fell back past it (it could not be read): counting it would
    delete the one just written, so it stays, for the user to inspect, until its step is saved again.
    """
    kept = 0
    for old in reversed([p for p in checkpoint_dirs(output_dir) if checkpoint_step(p) <= step]):
        if kept < keep and intact(old):
            kept += 1
        else:
            shutil.rmtree(old, ignore_errors=True)


def intact(checkpoint: Path) -> bool:
    """Whether rotation may keep ``checkpoint``: its files are as its manifest lists them, which is hashed only if this process
    has not already found it (written, or checked by a resume) with no file changed since; a checkpoint with no manifest
    (written before manifests) counts as intact if its ``trainer_state.pt`` is there."""
    found = known(checkpoint)
    if found is not None:
        return found
    if (checkpoint / MANIFEST).is_file():
        return mismatch(checkpoint) is None
    return (checkpoint / "trainer_state.pt").is_file()


def checkpoint_step(path: Path) -> int:
    """The step of a ``checkpoint-<step>`` directory."""
    match = CHECKPOINT_RE.match(path.name)
    if match is None:
        raise ValueError(f"'{path}' is not a checkpoint-<step> directory")
    return int(match.group(1))


def checkpoint_dirs(output_dir: Path) -> list[Path]:
    """Every ``checkpoint-<step>`` directory in ``output_dir``, oldest first, whether or not its files are all there."""
    if not output_dir.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in output_dir.iterdir() if (m := CHECKPOINT_RE.match(p.name)) and p.is_dir()]
    return [p for _, p in sorted(found)]


def list_checkpoints(output_dir: Path) -> list[Path]:
    """Complete checkpoints in ``output_dir`` (those with a ``trainer_state.pt``), oldest first."""
    return [p for p in checkpoint_dirs(output_dir) if (p / "trainer_state.pt").is_file()]


def last_checkpoint_note(output_dir: Path) -> str:
    """Where a run that stops on an error can be resumed from, for its message."""
    kept = list_checkpoints(output_dir)
    return f"{kept[-1]} is intact" if kept else "no checkpoint had been written yet"


@contextlib.contextmanager
def reading(path: Path) -> Iterator[None]:
    """Within the block, which reads ``path``, an error becomes :class:`UnreadableCheckpoint` naming it, in one line.

    Any exception but a ConfigError (a file that reads but does not fit the run) or one that already names its file:
    a damaged pickle calls torch's rebuild functions with whatever bytes it holds, so truncated, overwritten and
    bit-flipped torch.save files raised RuntimeError, UnpicklingError, EOFError, KeyError, IndexError,
    UnicodeDecodeError, ValueError, AssertionError, TypeError, AttributeError and struct.error in a trial of 40,000
    of them; safetensors raises SafetensorError. (1,011 of those files loaded without error: a flipped byte inside a
    tensor is not detected.)
    """
    try:
        yield
    except (ConfigError, UnreadableCheckpoint):
        raise
    except Exception as exc:
        if not path.exists():
            raise UnreadableCheckpoint(path, "is missing") from exc
        # The first sentence only: torch's and transformers' messages run to several lines of advice.
        detail = str(exc).strip().splitlines()[0].split(". ")[0] if str(exc).strip() else ""
        raise UnreadableCheckpoint(path, f"is truncated or corrupt ({type(exc).__name__}{': ' + detail if detail else ''})") from exc


def load_trainer_state(checkpoint: Path) -> dict[str, Any]:
    """Read ``trainer_state.pt`` with ``weights_only=True``; a file that needs more is refused, not run.

    Raises :class:`UnreadableCheckpoint` when it is missing, truncated or corrupt, or holds other objects.
    """
    path = checkpoint / "trainer_state.pt"
    with reading(path):
        try:
            return torch.load(path, weights_only=True)
        except pickle.UnpicklingError:
            # torch.save writes a zip archive: one that opens but will not unpickle holds something other than
            # tensors and plain values; bytes that are no archive are damage, which reading() reports.
            if not zipfile.is_zipfile(path):
                raise
            raise UnreadableCheckpoint(path, "holds objects other than tensors and plain values, so it is not loaded "
                                             "(an older or altered checkpoint)") from None


def load_model_weights(model: Any, directory: Path, load_adapter: Callable[[Any, Path], None] | None = None) -> None:
    """Load ``model/`` of an LM checkpoint into ``model``: every weight, or with ``load_adapter`` (the caller's LoRA loader,
    :func:`grpo_lm.lm.models.load_adapter_weights`) the adapter alone, each accounted for.

    Raises :class:`UnreadableCheckpoint` naming the weights file when it is missing, truncated or corrupt, or lacks weights.
    """
    if load_adapter is not None:
        from peft.utils import SAFETENSORS_WEIGHTS_NAME

        with reading(directory / SAFETENSORS_WEIGHTS_NAME):
            load_adapter(model, directory)
        return
    from transformers.utils import logging

    index = directory / "model.safetensors.index.json"
    weights = index if index.is_file() else directory / "model.safetensors"
    verbosity = logging.get_verbosity()
    logging.set_verbosity_error()  # the missing weights are reported below in one line, not in transformers' table
    try:
        with reading(weights):
            # The run's own config, not the file beside the weights: without config.json transformers would build its default model.
            loaded, info = type(model).from_pretrained(directory, config=copy.deepcopy(model.config), dtype=model.dtype,
                                                       use_safetensors=True, output_loading_info=True)
    finally:
        logging.set_verbosity(verbosity)
    missing = sorted(info["missing_keys"]) + sorted(str(k) for k in info["mismatched_keys"])
    if missing:
        raise UnreadableCheckpoint(weights, f"lacks {len(missing)} of the model's weights ({missing[0]}, ...)")
    model.load_state_dict(loaded.state_dict())


def load_scheduler_state(scheduler: torch.optim.lr_scheduler.LRScheduler, state: dict[str, Any]) -> None:
    """Restore a learning-rate schedule's position, and set the rate that this run's schedule gives there.

    The schedule is this run's, built from its max_steps, not the saved run's (as transformers' Trainer
    does on resume): a run continued to a larger max_steps goes on as a run planned that long would from
    the same update. The saved rate is the old schedule's, so it is replaced; under the same max_steps
    (a crash, a signal) the two are equal. A schedule of the user's own (Trainer's ``optimizers``) that is not a
    ``LambdaLR`` is restored as saved, its rate with the optimizer's state.
    """
    scheduler.load_state_dict(state)
    if not isinstance(scheduler, torch.optim.lr_scheduler.LambdaLR):
        return
    for group, base, fn in zip(scheduler.optimizer.param_groups, scheduler.base_lrs, scheduler.lr_lambdas):
        group["lr"] = base * fn(scheduler.last_epoch)


def read_checkpoint(checkpoint: Path, load_files: Callable[[Path], None] | None = None) -> dict[str, Any]:
    """A checkpoint's trainer state, after ``load_files`` (LM mode's weights) has read the rest; raises
    :class:`UnreadableCheckpoint` naming the first file that cannot be read.

    Its files are checked against its manifest first, so nothing of a damaged checkpoint is loaded. One without a manifest
    is read unverified if it was written before manifests, and refused if its trainer state says it had one.
    """
    try:
        verified = (checkpoint / MANIFEST).is_file()
        if verified and (found := mismatch(checkpoint)) is not None:
            raise UnreadableCheckpoint(*found)
        state = load_trainer_state(checkpoint)
        if not verified and state.get(WITH_MANIFEST):
            raise UnreadableCheckpoint(checkpoint / MANIFEST, "is missing")
        if load_files is not None:
            load_files(checkpoint)
    except UnreadableCheckpoint:
        remember(checkpoint, False)  # the rotation deletes it first
        raise
    return state


def resume_checkpoint(output_dir: Path, load_files: Callable[[Path], None] | None = None,
                      log: Callable[[str], Any] = print, names: dict[str, str] = FLAGS) -> tuple[Path, dict[str, Any]]:
    """The newest checkpoint in ``output_dir`` that reads in full, and its trainer state.

    ``load_files`` loads the rest of a checkpoint (LM mode's weights) and raises :class:`UnreadableCheckpoint` if it
    cannot. Newer checkpoints that could not be read are named in one warning line; when none can be read, a
    ConfigError names each. Nothing is deleted here: a damaged checkpoint stays for the user to inspect, until the
    resumed run saves that step again or its rotation reaches it (:func:`rotate`). ``names``: how the message names the
    options (:data:`FLAGS`).
    """
    problems: list[str] = []
    for checkpoint in reversed(checkpoint_dirs(output_dir)):
        try:
            state = read_checkpoint(checkpoint, load_files)
        except UnreadableCheckpoint as exc:
            problems.append(str(exc))
            continue
        if problems:
            log(f"warning: resume: {'; '.join(problems)}; falling back to {checkpoint}")
        return checkpoint, state
    raise ConfigError(f"resume: {'; '.join(problems)}; no checkpoint in '{output_dir}' can be read, so there is nothing to resume "
                      f"from: restore one, or use {names['overwrite']} to start again")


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


def given_checkpoint(output_dir: Path, path: str | Path, load_files: Callable[[Path], None] | None = None) -> tuple[Path, dict[str, Any]]:
    """Trainer's ``resume_from_checkpoint`` path: that ``checkpoint-<step>`` of ``output_dir`` and its trainer state, read in
    full (``load_files`` as :func:`resume_checkpoint`'s), or one ConfigError naming it. A checkpoint of another directory is
    refused: the run's metrics and completions before it are in its own."""
    checkpoint = Path(path)
    if not checkpoint.is_dir() or not CHECKPOINT_RE.match(checkpoint.name):
        raise ConfigError(f"resume_from_checkpoint: '{path}' is not a checkpoint-<step> directory")
    if checkpoint.resolve().parent != output_dir.resolve():
        raise ConfigError(f"resume_from_checkpoint: '{path}' is not a checkpoint of output_dir '{output_dir}'; a run resumes in its own "
                          "directory, so set output_dir to the checkpoint's")
    try:
        state = read_checkpoint(checkpoint, load_files)
    except UnreadableCheckpoint as exc:
        raise ConfigError(f"resume_from_checkpoint: {exc}; give another checkpoint, or True for the newest that reads") from None
    return output_dir / checkpoint.name, state


def check_run_dir(out: Path, *, markers: tuple[str, ...], resume: bool, overwrite: bool, names: dict[str, str] = FLAGS) -> None:
    """Refuse ``out``, leaving it untouched, when it holds a run (one of ``markers`` or a checkpoint) and
    neither resume nor overwrite was asked for, or when resume was asked for and there is no checkpoint.
    ``names``: how the messages name the two options (:data:`FLAGS`, or the Python API's)."""
    if resume and not checkpoint_dirs(out):
        raise ConfigError(f"resume: '{out}' has no checkpoint to resume from; drop {names['resume']} to start a new run")
    holds_run = out.is_dir() and (any((out / m).exists() for m in markers) or bool(checkpoint_dirs(out)))
    if holds_run and not resume and not overwrite:
        raise ConfigError(f"output_dir: '{out}' already holds a run; pass {names['resume']} to continue it or {names['overwrite']} "
                          "to replace it")


def prepare_run_dir(out: Path, *, own: tuple[str, ...], overwrite: bool) -> None:
    """Create ``out``; with overwrite, first delete the run's ``own`` files and its checkpoints, and nothing else."""
    if overwrite and out.is_dir():
        for item in out.iterdir():
            if item.name in own or item.name.startswith(("checkpoint-", ".checkpoint-")):
                shutil.rmtree(item) if item.is_dir() else item.unlink()
    out.mkdir(parents=True, exist_ok=True)
