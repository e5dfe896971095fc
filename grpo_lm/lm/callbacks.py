"""``callbacks=[...]``: transformers' ``TrainerCallback`` objects in the LM loop, as TRL's and Trainer's trainers call them.

:class:`Callbacks` keeps a real ``transformers.TrainerState`` (``global_step``, ``max_steps``, ``epoch``, ``log_history``, ...) and
``TrainerControl``, and calls the events through transformers' own ``CallbackHandler``, which clears the control flags where
Trainer's does and passes Trainer's keywords: ``model``, ``processing_class``, ``optimizer``, ``lr_scheduler`` (the dataloaders
are None: the loop has none). The events, in order: ``on_init_end``; ``on_train_begin``; ``on_evaluate`` for the held-out
evaluation before the first step (as Trainer's ``eval_on_start``); then each step ``on_step_begin``, ``on_step_end``,
``on_evaluate``, ``on_log``, ``on_save`` (the last three when the step evaluates, writes a metrics row, saves); ``on_train_end``
once the final outputs are written. Evaluating before logging is ours: a step's held-out scores are part of its row.

The trainer plays Trainer's ``DefaultFlowCallback``: before ``on_step_end`` it sets ``should_log``, ``should_evaluate``,
``should_save`` and ``should_training_stop`` to its own schedule (logging_steps, eval_strategy, save_steps, the last step), so a
callback sees the plan and may add to it or cancel it; the trainer then does what the flags say (a save asked for inside a
generation round of several optimizer steps is taken, and ``on_save`` called, at the round's end). A stop asked for by a callback
makes that step the last: it is evaluated, logged and saved as a last step is, and final/ and summary.json are written. No
other default callback is added: the progress bar, the printed lines and the tracker are the trainer's own, and TRL's
``ProgressCallback`` / ``PrinterCallback`` or report_to's integrations would show every row a second time.

``args`` is a read-only view of the run's ``GRPOConfig``: its fields, the few ``TrainingArguments`` properties callbacks read
(``process_index``, ``should_save``, ...), and TRL's default for every TRL option grpo-lm does not implement, which is
the only value such an option can have here. A callback that raises stops the run with a :class:`~grpo_lm.errors.CallbackError`
naming it and the event; the checkpoints already written are left as they are.

With ``metric_for_best_model`` the state keeps ``best_metric`` and ``best_global_step`` as Trainer's ``_determine_best_metric``
does: after each step's ``on_evaluate`` (not the one before the first step, as Trainer's ``eval_on_start``), and, on resuming,
from the rows logged before. So transformers' ``EarlyStoppingCallback`` works as in Trainer; what it needs
(``metric_for_best_model``, an ``eval_strategy``, a score the evaluation reports) is checked before anything is written
(:func:`check_best_metric`). ``load_best_model_at_end`` is not implemented (refused).
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from accelerate import Accelerator
from transformers import EarlyStoppingCallback, TrainerCallback, TrainerControl, TrainerState
from transformers.trainer_callback import CallbackHandler

from grpo_lm.checkpoints import last_checkpoint_note
from grpo_lm.config import GRPOConfig
from grpo_lm.errors import CallbackError, ConfigError
from grpo_lm.lm import distributed as dist
from grpo_lm.trl_options import UNIMPLEMENTED

FLAGS = ("should_log", "should_evaluate", "should_save", "should_training_stop")
"""The control flags the loop acts on (``should_epoch_stop`` is not one: the loop runs steps, not epochs)."""


def check_callbacks(callbacks: Sequence[Any] | None) -> list[Any]:
    """``callbacks`` as a list, each a ``TrainerCallback`` instance or class, or one ConfigError naming the first that is not."""
    for callback in callbacks or []:
        if not (isinstance(callback, TrainerCallback) or (isinstance(callback, type) and issubclass(callback, TrainerCallback))):
            raise ConfigError(f"callbacks: expected transformers.TrainerCallback instances or classes, got {callback!r}")
    return list(callbacks or [])


def held_out_metrics(has_answers: bool, reward_names: Sequence[str], episodes: bool) -> list[str]:
    """The scores the run's held-out evaluation reports (:mod:`grpo_lm.lm.evaluation`), as ``on_evaluate`` names them."""
    names = ["accuracy"] if has_answers else []
    names += ["reward_mean", *(f"rewards/{name}/mean" for name in reward_names)]
    names += ["turns/mean", "tool_calls/mean", "tool_errors/mean"] if episodes else []
    return [f"eval_{name}" for name in names]


def check_best_metric(cfg: GRPOConfig, callbacks: Sequence[Any], metrics: Sequence[str]) -> None:
    """Refuse in one line, before anything is written, what Trainer would only meet once training runs: an
    ``EarlyStoppingCallback`` without ``metric_for_best_model`` or without evaluations during training (``eval_strategy``), and a
    ``metric_for_best_model`` that the held-out evaluation does not report (``metrics``: :func:`held_out_metrics`)."""
    stoppers = [c for c in callbacks if isinstance(c, EarlyStoppingCallback) or (isinstance(c, type) and issubclass(c, EarlyStoppingCallback))]
    if stoppers and cfg.metric_for_best_model is None:
        raise ConfigError(f"metric_for_best_model: EarlyStoppingCallback stops when it stops improving, and it is not set; set it to one "
                          f"of {', '.join(metrics)}, with eval_strategy steps or epoch")
    if stoppers and cfg.eval_strategy == "no":
        raise ConfigError("eval_strategy: EarlyStoppingCallback needs held-out evaluations during training; set eval_strategy steps or epoch")
    if cfg.metric_for_best_model is None:
        return
    if not cfg.evaluates:
        raise ConfigError(f"metric_for_best_model: '{cfg.metric_for_best_model}' is a held-out score, and the run has no held-out "
                          "evaluation; set eval_strategy steps or epoch")
    if best_metric_key(cfg.metric_for_best_model) not in metrics:
        raise ConfigError(f"metric_for_best_model: '{cfg.metric_for_best_model}' is not a held-out score of this run; choose one of "
                          f"{', '.join(metrics)}")


def best_metric_key(name: str) -> str:
    """``metric_for_best_model`` as ``on_evaluate`` names the score, with Trainer's ``eval_`` prefix.

    >>> best_metric_key("accuracy"), best_metric_key("eval_accuracy")
    ('eval_accuracy', 'eval_accuracy')
    """
    return name if name.startswith("eval_") else f"eval_{name}"


class CallbackArgs:
    """``args`` as a callback reads it: the config's fields, then ``TrainingArguments``' process properties, then TRL's defaults."""

    def __init__(self, cfg: GRPOConfig, accelerator: Accelerator) -> None:
        main = accelerator.is_main_process
        extra = {"process_index": accelerator.process_index, "local_process_index": accelerator.local_process_index,
                 "should_save": main, "should_log": main, "train_batch_size": cfg.per_device_train_batch_size}
        object.__setattr__(self, "_cfg", cfg)
        object.__setattr__(self, "_extra", extra)

    def __getattr__(self, name: str) -> Any:
        cfg, extra = object.__getattribute__(self, "_cfg"), object.__getattribute__(self, "_extra")
        if hasattr(cfg, name):
            return getattr(cfg, name)
        if name in extra:
            return extra[name]
        if name in UNIMPLEMENTED:
            return copy.deepcopy(UNIMPLEMENTED[name])
        raise AttributeError(f"GRPOConfig has no option {name!r}")

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError(f"args.{name}: the run's options are read-only in a callback; set them in GRPOConfig")

    def to_dict(self) -> dict[str, Any]:
        """Every option, as ``TrainingArguments.to_dict`` gives them (integrations log it)."""
        return {**copy.deepcopy(UNIMPLEMENTED), **dataclasses.asdict(object.__getattribute__(self, "_cfg"))}


class _Handler(CallbackHandler):
    """transformers' ``CallbackHandler``, without its warning about a missing ``DefaultFlowCallback`` (the trainer plays that
    part), and naming the callback and the event when one raises."""

    def __init__(self, callbacks: Sequence[Any], output_dir: Path) -> None:
        # Not the parent's __init__, which warns. output_dir: the run's, for the note on its checkpoints when a callback raises.
        self.output_dir = output_dir
        self.callbacks: list[TrainerCallback] = []
        for callback in callbacks:
            self.add_callback(callback)  # a class is instantiated, as Trainer does
        self.model = self.processing_class = self.optimizer = self.lr_scheduler = None
        self.train_dataloader = self.eval_dataloader = None

    def call_event(self, event: str, args: Any, state: TrainerState, control: TrainerControl, **kwargs: Any) -> TrainerControl:
        for callback in self.callbacks:
            try:
                result = getattr(callback, event)(args, state, control, model=self.model, processing_class=self.processing_class,
                                                  optimizer=self.optimizer, lr_scheduler=self.lr_scheduler,
                                                  train_dataloader=None, eval_dataloader=None, **kwargs)
            except Exception as exc:
                detail = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
                raise CallbackError(f"callback {type(callback).__name__}.{event} raised {type(exc).__name__}"
                                    f"{': ' + detail if detail else ''} at step {state.global_step}, so the run stopped; "
                                    f"{last_checkpoint_note(self.output_dir)}") from exc
            if result is not None:  # a callback may return the control it changed, or change it in place
                control = result
        return control


class Callbacks:
    """The run's callbacks, ``TrainerState`` and ``TrainerControl``; each method is one event of the loop.

    Args:
        callbacks: ``TrainerCallback`` instances or classes (:func:`check_callbacks`).
        cfg: the run's config (max_steps resolved).
        accelerator: the run's processes (which one is the main one; flags agreed between them).
        output_dir: the run's directory, for the note on its checkpoints when a callback raises.
        train_prompts: prompts in the train split, for ``state.epoch``.
        model, processing_class, optimizer, lr_scheduler: what every event passes as keywords, as Trainer's.
    """

    def __init__(self, callbacks: Sequence[Any], cfg: GRPOConfig, accelerator: Accelerator, output_dir: Path, train_prompts: int, *,
                 model: Any, processing_class: Any, optimizer: Any, lr_scheduler: Any) -> None:
        self.cfg, self.accelerator, self.train_prompts = cfg, accelerator, train_prompts
        self.handler = h = _Handler(callbacks, output_dir)
        h.model, h.processing_class, h.optimizer, h.lr_scheduler = model, processing_class, optimizer, lr_scheduler
        self.args = CallbackArgs(cfg, accelerator)
        assert cfg.prompts_per_step is not None
        self.state = TrainerState(
            max_steps=cfg.max_steps, logging_steps=cfg.logging_steps, eval_steps=cfg.eval_interval(), save_steps=cfg.save_steps,
            train_batch_size=cfg.per_device_train_batch_size,
            num_train_epochs=math.ceil(math.ceil(cfg.max_steps / cfg.steps_per_round) * cfg.prompts_per_step / train_prompts),
            is_local_process_zero=accelerator.is_local_main_process, is_world_process_zero=accelerator.is_main_process)
        self.control = TrainerControl()
        self.stopped_early = False  # a callback's should_training_stop ended the run before its last step
        self.last = False  # whether the step in progress is the run's last (max_steps, or the max_completions budget)
        self.prompts_consumed = 0  # train prompts sampled so far, as at() was last told

    def train_end(self, model: Any) -> None:
        """``on_train_end``, given the trained model as the run's final/ holds it (with merge_adapter_on_save, the merged one)."""
        self.handler.model = model
        self.event("on_train_end")

    def event(self, name: str, **kwargs: Any) -> None:
        """Call ``name`` on every callback (through the handler, which clears the flags Trainer clears before it)."""
        self.control = getattr(self.handler, name)(self.args, self.state, self.control, **kwargs)

    def at(self, step: int, prompts_consumed: int, num_tokens: int) -> None:
        """The state after ``step``: global_step, the fractional epoch and the tokens seen (TRL's num_tokens)."""
        self.state.global_step, self.state.epoch = step, prompts_consumed / self.train_prompts
        self.state.num_input_tokens_seen, self.prompts_consumed = num_tokens, prompts_consumed

    def eval_point(self, epoch_before: int) -> bool:
        """Whether eval_strategy evaluates after this step: every eval_interval() steps, or when the step finished an epoch
        (``epoch_before``: whole epochs of prompts consumed before it)."""
        if self.cfg.eval_strategy == "steps":
            return self.state.global_step % self.cfg.eval_interval() == 0
        if self.cfg.eval_strategy == "epoch":
            return self.prompts_consumed // self.train_prompts > epoch_before
        return False

    def train_begin(self, history: list[dict[str, Any]]) -> None:
        """``on_train_begin``, with ``log_history`` the rows already logged (a resumed run's, up to its checkpoint), and the best
        metric of their held-out scores, which Trainer would read back from its checkpoint's state."""
        self.state.log_history = history
        for row in history:
            self.track_best({k[len("eval/"):]: v for k, v in row.items() if k.startswith("eval/")}, row["step"])
        self.event("on_train_begin")

    def step_end(self, *, epoch_before: int, last: bool) -> None:
        """The schedule into the flags, as Trainer's DefaultFlowCallback sets them, then ``on_step_end``. ``epoch_before``: whole
        epochs consumed before the step (for eval_strategy epoch); ``last``: the run's last step, which is evaluated and saved too
        (so that resuming with a larger max_steps trains the run further). A row is written every logging_steps and at each
        evaluation and save point."""
        evaluate = self.cfg.evaluates and (last or self.eval_point(epoch_before))
        self.last, step, every = last, self.state.global_step, self.cfg.save_steps
        saves = every > 0 and (step % every == 0 or last)
        logs = step % self.cfg.logging_steps == 0 or (step == 1 and self.cfg.logging_first_step)
        plan = dict(should_log=logs or evaluate or last or (every > 0 and step % every == 0), should_evaluate=evaluate,
                    should_save=saves, should_training_stop=last)
        for flag, value in plan.items():
            setattr(self.control, flag, getattr(self.control, flag) or value)
        self.event("on_step_end")
        self.settle()
        if self.control.should_evaluate and not self.cfg.evaluates:
            raise ConfigError(f"should_evaluate: a callback asked for an evaluation at step {self.state.global_step}, but the run has "
                              "no held-out evaluation; set eval_strategy or num_eval_prompts")

    def evaluated(self, scores: dict[str, Any]) -> None:
        """``on_evaluate``, the scores named as Trainer names them (``eval_accuracy``, ``eval_reward_mean``, ...). The row that holds
        them is written, as Trainer logs every evaluation."""
        self.event("on_evaluate", metrics={f"eval_{k}": v for k, v in scores.items()})
        self.track_best(scores, self.state.global_step)
        self.control.should_log = True
        self.settle()

    def track_best(self, scores: dict[str, Any], step: int) -> None:
        """Trainer's ``_determine_best_metric`` after a step's evaluation (step 0's, the one before training, is not one): a
        ``metric_for_best_model`` better than ``best_metric`` becomes it, at ``best_global_step``."""
        cfg, state = self.cfg, self.state
        value = scores.get(best_metric_key(cfg.metric_for_best_model)[len("eval_"):]) if cfg.metric_for_best_model else None
        if value is None or step == 0:
            return
        if state.best_metric is None or (value > state.best_metric if cfg.greater_is_better else value < state.best_metric):
            state.best_metric = value
            if cfg.save_steps > 0:  # Trainer's save_strategy steps; with no checkpoints it records no step
                state.best_global_step = step

    def logged(self, row: dict[str, Any]) -> None:
        """A metrics row was written: it joins ``log_history`` (with its step), and ``on_log`` gets it (without)."""
        self.state.log_history.append(dict(row))
        self.event("on_log", logs={k: v for k, v in row.items() if k != "step"})
        self.settle()

    def settle(self) -> None:
        """After an event: every process acts on a flag any process's callbacks set (a save or a stop is a step all take
        together), and a stop a callback asked for before the run's last step makes this step a last one: logged, evaluated
        (where the run evaluates and it has not yet) and saved, as a last step is."""
        if self.handler.callbacks and self.accelerator.num_processes > 1:
            raised = dist.sum_over_processes(self.accelerator, {f: float(getattr(self.control, f)) for f in FLAGS})
            for flag, votes in raised.items():
                setattr(self.control, flag, votes > 0)
        c = self.control
        if c.should_training_stop and not self.last:
            self.stopped_early = True
            c.should_log, c.should_evaluate = True, c.should_evaluate or self.cfg.evaluates
            c.should_save = c.should_save or self.cfg.save_steps > 0
