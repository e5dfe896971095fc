"""The LM-mode GRPO loop: sample G completions per prompt, score, normalise in the group, update.

:class:`GRPOTrainer` has TRL's signature, and the CLI's ``grpo-lm train`` is this same class given a config alone: there
is one trainer. It is the conductor: it wires the parts and runs the loop (sample -> score -> advantages -> update ->
log -> checkpoint). The parts live in modules named for what they do: TRL's arguments (:mod:`~grpo_lm.lm.trl_arguments`),
preparation (:mod:`~grpo_lm.lm.preparation`), the rollout (:mod:`~grpo_lm.lm.rollouts`), the update
(:mod:`~grpo_lm.lm.update`), evaluation (:mod:`~grpo_lm.lm.evaluation`) and the run's outputs (:mod:`~grpo_lm.lm.run_log`).
The maths is shared with classic-control mode: :mod:`grpo_lm.advantages` and :mod:`grpo_lm.losses`. Trainer's
``callbacks`` are called at each event of the loop (:mod:`~grpo_lm.lm.callbacks`), and the run's directory is
:mod:`~grpo_lm.lm.run_dir`'s.

One *step* is one optimizer step, as TRL's: a generation round samples ``prompts_per_step`` prompts (N*G completions) and
is trained for ``steps_per_round`` steps, ``num_iterations`` passes over its parts (:mod:`~grpo_lm.lm.rounds`; one by
default). ``max_steps``, ``logging_steps``, ``save_steps`` and ``eval_steps`` count steps; checkpoints are taken at a round's
end (a save asked for inside one waits for it) or at the last step. Micro-batching splits only the forward/backward, with
the optimizer step's loss normalisers, so it never changes the update. Under data parallel the processes split each
round's prompts into shards of whole groups and gather the rewards before any group statistic (:mod:`grpo_lm.lm.distributed`);
the main process alone evaluates and writes. With ``use_peft`` the policy is a LoRA adapter on the frozen model, and the KL
reference is the same model with the adapter off. Faults stop the run with its checkpoints intact: a reward function that
misbehaves, a callback that raises, or ``max_nonfinite_steps`` updates in a row with a non-finite loss or gradient (each one
skipped). SIGINT and SIGTERM save a checkpoint at the end of the round in progress, then stop.
"""

from __future__ import annotations

import contextlib
import copy
import functools
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from accelerate import Accelerator
from accelerate.utils import set_seed
from datasets import Dataset
from peft import LoraConfig
from tqdm.auto import tqdm
from transformers import PreTrainedModel, PreTrainedTokenizerBase

from grpo_lm.checkpoints import StopSignals, check_run_dir, prepare_run_dir, save_checkpoint, set_rng_state
from grpo_lm.config import GRPOConfig
from grpo_lm.errors import ConfigError, TrainingInterrupted
from grpo_lm.launch import process_state
from grpo_lm.lm import distributed as dist
from grpo_lm.lm import fsdp
from grpo_lm.lm.callbacks import Callbacks, check_best_metric, check_callbacks, held_out_metrics
from grpo_lm.lm.episodes import ChatEpisodes
from grpo_lm.lm.evaluation import evaluate, evaluate_episodes, evaluate_sampled
from grpo_lm.lm.generation import Rollout
from grpo_lm.lm.models import add_lora_adapter, enable_gradient_checkpointing, save_policy
from grpo_lm.lm.preparation import check_episodes_and_prompts, check_parallel_layout, choose_forward, load_data, prepare_model
from grpo_lm.lm.rollouts import Sampler
from grpo_lm.lm.rounds import Round
from grpo_lm.lm.run_dir import OWN_FILES, PYTHON_NAMES, RUN_MARKERS, nothing_to_do, output_dir, resume_point, run_config, run_name
from grpo_lm.lm.run_log import RunLog
from grpo_lm.lm.tasks import has_answers, overlapping_prompts
from grpo_lm.lm.trl_arguments import (
    RewardFuncs,
    RewardTokenizers,
    build_environment,
    load_rewards,
    model_argument,
    optimizers_argument,
    peft_argument,
)
from grpo_lm.lm.update import Updater, build_optimizer
from grpo_lm.outputs import peak_memory_mb, read_jsonl
from grpo_lm.trackers import check_tracker, start_tracker


class GRPOTrainer:
    """GRPO on a causal LM, with TRL's signature; ``.train()`` runs it and returns the summary.

    Every argument may be left out, so that a config alone describes a run, as ``grpo-lm train`` gives it: ``model`` is then
    ``args.model_name_or_path``, ``reward_funcs`` ``args.reward_funcs`` (or the task's), the data ``args.dataset_name`` (or ``task``).

    Args:
        model: a local path or hub id, or a loaded ``PreTrainedModel``.
        reward_funcs: a callable, a registered name or spec (``grpo-lm rewards``), a reward model (a directory, a hub id or loaded), or a list.
        args: a :class:`grpo_lm.GRPOConfig`; TRL's option names are fields of it.
        train_dataset: a ``datasets.Dataset`` with a ``prompt`` column (text or messages) and, for accuracy, ``answer``.
        eval_dataset: the held-out ``Dataset``; without it ``eval_fraction`` of ``train_dataset`` is held out.
        processing_class, reward_processing_classes: the policy's tokenizer (default its own); one per reward function (None: a model's own).
        peft_config: a ``peft.LoraConfig``: train that adapter instead of every weight (``use_peft``).
        tools: TRL's ``tools``: typed, docstringed functions the model may call (the chat template's ``<tool_call>`` format for
            conversational prompts, ``<tool>name(args)</tool>`` for text); the final answer is scored by ``reward_funcs``.
        environment_factory: TRL's ``environment_factory``: makes one object per episode, whose public methods are its tools,
            ``reset(**row)`` returns text for the prompt, and an optional ``get_reward()`` scores the episode; rewards get the
            objects as ``environments`` (:class:`grpo_lm.lm.environments.FactoryEnvironment`).
        callbacks: ``transformers.TrainerCallback`` instances or classes, called as Trainer calls them (:mod:`grpo_lm.lm.callbacks`).
        optimizers: Trainer's ``(optimizer, scheduler)``, over the parameters of the loaded ``model``; either may be None.
        log: where progress lines go.

    The parts, once built: ``sampler`` (:class:`~grpo_lm.lm.rollouts.Sampler`), ``updater``, ``run_log``; ``state``, Trainer's
    (``log_history``: the rows written); ``model``, the policy, after ``train()`` the trained model as final/ holds it.
    """

    option_names = PYTHON_NAMES  # how messages name the resume and overwrite options; the CLI's subclass names its flags

    def __init__(self, model: str | PreTrainedModel | None = None, reward_funcs: RewardFuncs | None = None, args: GRPOConfig | None = None,
                 train_dataset: Dataset | None = None, eval_dataset: Dataset | None = None, processing_class: PreTrainedTokenizerBase | None = None,
                 reward_processing_classes: RewardTokenizers | None = None, callbacks: Sequence[Any] | None = None,
                 optimizers: tuple[Any, Any] = (None, None), peft_config: LoraConfig | None = None,
                 tools: Sequence[Callable[..., Any]] | None = None, environment_factory: Callable[[], Any] | None = None, log: Any = print):
        cfg = args if args is not None else GRPOConfig()
        if not isinstance(cfg, GRPOConfig):
            raise ConfigError(f"args: expected a grpo_lm.GRPOConfig, got {type(cfg).__module__}.{type(cfg).__name__}; "
                              "build grpo_lm.GRPOConfig, which takes TRL's option names")
        self.cfg = cfg
        # The data is a built-in task: the options not given take the task's preset, as on the command line (grpo_lm.config).
        self.builtin_data = train_dataset is None and eval_dataset is None and not cfg.dataset_name
        if self.builtin_data:
            cfg.apply_presets()
        given_model = model_argument(cfg, model)
        self.peft_config = peft_argument(cfg, peft_config)
        # The process group comes first: the processes agree on the output directory, and only the main one talks.
        state, on_cpu = process_state(cfg.device)
        self.is_main = state.is_main_process
        self.log = log if self.is_main else (lambda *args, **kwargs: None)
        self.reshard = fsdp.sharding(cfg.fsdp)  # FSDP2's reshard_after_forward, None when the model is not sharded
        self.sharded = self.reshard is not None
        num_shards = check_parallel_layout(cfg, state.num_processes, self.sharded)
        self.given_callbacks, self.given_optimizers = check_callbacks(callbacks), optimizers_argument(cfg, optimizers, given_model, self.sharded)
        # Everything that can be checked is checked before the output directory is touched: an error
        # never leaves a half-made run, nor deletes the run that --overwrite would have replaced.
        check_tracker(cfg.report_to)
        self.rewards, self.reward_specs = load_rewards(cfg, reward_funcs, reward_processing_classes, tools, environment_factory)
        # The held-out line and plot lead with exact-match accuracy for a built-in task or the default reward (itself an exact
        # match), and with the rewards the user chose otherwise: those are what the run optimises.
        own_rewards = not self.builtin_data and (reward_funcs is not None or bool(cfg.reward_funcs))
        self.data_name = cfg.task if self.builtin_data else cfg.dataset_name if cfg.dataset_name else "train_dataset"
        self.data, data_key = load_data(cfg, train_dataset, eval_dataset, hold_out=cfg.evaluates)
        self.env_name, self.env, env_tools = build_environment(cfg, self.rewards.names, tools, environment_factory)
        self.has_answers = has_answers(self.data)
        check_best_metric(cfg, self.given_callbacks, held_out_metrics(self.has_answers, self.rewards.names, self.env is not None))
        cfg.resolve_max_steps(len(self.data["train"]))
        self.output_dir = output_dir(cfg, lambda: run_name(cfg, self.builtin_data, self.rewards.names, self.env_name))
        if cfg.resume:  # certain now; whether the directory may hold a run is known at train(), which may be told to resume
            check_run_dir(self.output_dir, markers=RUN_MARKERS, resume=True, overwrite=cfg.overwrite, names=self.option_names)
        with state.main_process_first():  # the main process builds and caches the built-in model; the others then load it
            model, self.tokenizer, self.model_path = prepare_model(cfg, self.data, data_key, self.log, model=given_model,
                                                                   tokenizer=processing_class)
        chat = check_episodes_and_prompts(cfg, model, self.tokenizer, self.model_path, self.data, episodes=self.env is not None,
                                          env_tools=env_tools, rewards=self.rewards)
        state.wait_for_everyone()  # every process has checked the directory before the main one writes to it
        if self.is_main:
            prepare_run_dir(self.output_dir, own=OWN_FILES, overwrite=cfg.overwrite)
        self.accelerator = Accelerator(cpu=on_cpu, project_dir=str(self.output_dir))
        # Seeded after the model is ready: whether it was built or loaded from the cache, the run then samples the same way.
        set_seed(cfg.seed, deterministic=cfg.full_determinism)
        self._build_parts(model, chat, own_rewards, num_shards)

    def _build_parts(self, model: Any, chat: ChatEpisodes | None, own_rewards: bool, num_shards: int) -> None:
        """The reference, the adapter, the resumed weights, the optimizer, and the sampler, updater and run log around them."""
        cfg, device = self.cfg, self.accelerator.device
        ref_model = None
        if cfg.beta > 0 and not cfg.use_peft:
            # The reference is the starting policy, frozen; beta == 0 never builds it, and under LoRA
            # it is the policy itself with the adapter switched off (Updater.reference_logprobs).
            ref_model = copy.deepcopy(model).eval().requires_grad_(False).to(device)
        if cfg.gradient_checkpointing:
            enable_gradient_checkpointing(model)
        if cfg.use_peft:
            model = add_lora_adapter(model, r=cfg.lora_r, alpha=cfg.lora_alpha, dropout=cfg.lora_dropout,
                                     target_modules=cfg.lora_target_modules, config=self.peft_config)
        # GRPOConfig(resume=True) reads its checkpoint now (after the reference copy and the adapter), before anything is printed.
        self._resume = functools.partial(resume_point, self.output_dir, sharded=self.sharded, use_peft=cfg.use_peft, log=self.log,
                                         names=self.option_names)
        self.resume_from, self.resume_state = self._resume(True, model) if cfg.resume else (None, None)

        prompt_group_size = cfg.num_generations if cfg.share_prompt_forward else 1
        fast, fast_sampling = choose_forward(cfg, model, self.sharded, self.log)
        if self.sharded:  # before the optimizer is built: it must hold the sharded parameters
            model = fsdp.shard(model, device, self.reshard)
            if ref_model is not None:
                ref_model = fsdp.shard(ref_model, device, self.reshard)
        # Only the trainable parameters: all of them, or under LoRA the adapter's.
        trainable = [p for p in model.parameters() if p.requires_grad]
        optimizer, scheduler = build_optimizer(cfg, model, fused=not self.sharded and device.type in ("cpu", "cuda"), given=self.given_optimizers)
        # Data parallel without a DDP wrapper: gradients are summed by dist.all_reduce_gradients, or by FSDP2's reduce-scatter.
        self.model = model.to(device)
        autocast = functools.partial(torch.autocast, device.type, dtype=torch.bfloat16, enabled=cfg.bf16)  # bf16: TRL's mixed precision
        self.callbacks = Callbacks(self.given_callbacks, cfg, self.accelerator, self.output_dir, len(self.data["train"]), model=self.model,
                                   processing_class=self.tokenizer, optimizer=optimizer, lr_scheduler=scheduler)
        self.sampler = Sampler(cfg, self.tokenizer, self.accelerator, self.rewards, self.data["train"], self._generation_view, autocast,
                               env=self.env, env_name=self.env_name, chat=chat, has_answers=self.has_answers, fast=fast_sampling,
                               prompt_group_size=prompt_group_size, num_shards=num_shards, trainer_state=self.callbacks.state)
        self.updater = Updater(cfg, self.accelerator, self.model, ref_model, optimizer, scheduler, trainable, autocast,
                               sharded=self.sharded, fast=fast, prompt_group_size=prompt_group_size, episodes=self.env is not None)
        self.eval_rows = (self.data["test"].select(range(min(cfg.eval_size, len(self.data["test"])))).to_list() if cfg.evaluates else [])
        overlap = overlapping_prompts(self.data)
        if overlap:
            self.log(f"warning: {overlap} of the {len(self.data['test'])} held-out prompts also appear in the train split, so held-out "
                     "scores partly measure recall; give a test split of distinct prompts (dataset_test_split or eval_dataset)")
        self.run_log = RunLog(cfg, self.output_dir, self.tokenizer, self.rewards.names, has_answers=self.has_answers,
                              own_rewards=own_rewards, is_main=self.is_main, log=self.log)
        self.state, self.run_log.on_write = self.callbacks.state, self.callbacks.logged  # Trainer's state; each row written is logged
        self.step = self.num_tokens = 0
        self.initial_eval: dict[str, float] | None = None
        self.round: Round | None = None  # the generation round being trained on; a resumed run starts a new one
        self.callbacks.event("on_init_end")

    def _generation_view(self) -> contextlib.AbstractContextManager[Any]:
        """The policy as generation needs it: its parameters whole (gathered once under FSDP2, for the whole of generation)."""
        return fsdp.gathered(self.model, bool(self.reshard)) if self.sharded else contextlib.nullcontext(self.model)

    # ---------------------------------------------------------------------- the run's directory ----
    def save_model(self, output_dir: str | None = None) -> None:
        """Trainer's save_model: the model as final/ holds it (under LoRA the adapter, merged with merge_adapter_on_save) and the
        tokenizer, into ``output_dir`` (default the run's). Under fsdp every process calls it (the weights are gathered)."""
        state_dict = fsdp.full_state_dict(self.model) if self.sharded else None
        if self.is_main:
            save_policy(self.accelerator.unwrap_model(self.model), self.tokenizer, Path(output_dir or self.output_dir),
                        merge=self.cfg.use_peft and self.cfg.merge_adapter_on_save, state_dict=state_dict)
        self.accelerator.wait_for_everyone()

    def _restore(self) -> None:
        assert self.resume_from is not None and self.resume_state is not None
        state = self.resume_state
        if self.sharded:
            fsdp.load_checkpoint(self.resume_from, self.model, self.updater.optimizer)
        else:
            self.updater.optimizer.load_state_dict(state["optimizer"])
        self.updater.load_state_dict(state)
        self.sampler.load_state_dict(state)
        self.step, self.num_tokens, self.initial_eval = state["step"], state["num_tokens"], state["initial_eval"]
        set_rng_state(state["rng"])

    def _checkpoint(self) -> Path:
        self.run_log.write_metrics(self.step)  # a resumed run starts after this step, so no row of it may wait unwritten
        state = {"step": self.step, "num_tokens": self.num_tokens, "initial_eval": self.initial_eval,
                 **self.sampler.state_dict(), **self.updater.state_dict()}
        optimizer = self.updater.optimizer
        if self.sharded:
            return fsdp.save_checkpoint(self.output_dir, self.step, self.model, optimizer, state, self.cfg.save_total_limit or 0, self.is_main)
        state["optimizer"] = optimizer.state_dict()
        path = self.output_dir / f"checkpoint-{self.step}"
        if self.is_main:
            path = save_checkpoint(self.output_dir, self.step, self.accelerator.unwrap_model(self.model), self.tokenizer, state,
                                   keep=self.cfg.save_total_limit or 0)
        self.accelerator.wait_for_everyone()
        return path

    # ------------------------------------------------------------------------------ the loop ----
    def generate_and_score(self) -> tuple[Rollout, dict[str, Any]]:
        """A round's batch, sampled, scored and given its advantages (:meth:`grpo_lm.lm.rollouts.Sampler.generate_and_score`)."""
        return self.sampler.generate_and_score(self.step)

    def optimize(self, rollout: Rollout, advantages: torch.Tensor, shards: list[slice] | None = None, *, old: torch.Tensor | None = None,
                 ref: torch.Tensor | None = None) -> dict[str, float]:
        """One optimizer step on this process's rows (:meth:`grpo_lm.lm.update.Updater.optimize`; ``old`` None: on-policy)."""
        return self.updater.optimize(rollout, advantages, shards, old=old, ref=ref)

    def evaluate(self) -> dict[str, float]:
        """Held-out greedy scores, and with num_generations_eval the sampled groups' (``sampled/*``). On the main process only (the
        others get {}), unless an engine shards the model."""
        if not (self.is_main or self.sharded):
            return {}
        with self._generation_view() as policy, self.sampler.autocast():
            if self.env is not None:
                scores = evaluate_episodes(self.sampler, policy, self.eval_rows) if self.is_main else {}
            else:
                scores = evaluate(policy, self.tokenizer, self.eval_rows, max_completion_length=self.cfg.max_completion_length,
                                  rewards=self.rewards, chat_template_kwargs=self.cfg.chat_template_kwargs,
                                  min_new_tokens=self.cfg.min_completion_length, repetition_penalty=self.cfg.repetition_penalty,
                                  generation_kwargs=self.cfg.generation_kwargs, trainer_state=self.state)
        if self.cfg.num_generations_eval:  # outside the view: sampling takes it itself
            scores.update(evaluate_sampled(self.sampler, self.eval_rows, self.cfg.num_generations_eval, self.step))
        return scores if self.is_main else {}

    @property
    def finished(self) -> bool:
        """max_steps done, or at the end of a round the budget of max_completions sampled."""
        budget, between_rounds = self.cfg.max_completions, self.round is None or self.round.done
        return self.step >= self.cfg.max_steps or (budget > 0 and between_rounds and self.sampler.completions_sampled >= budget)

    def train(self, resume_from_checkpoint: bool | str | None = None) -> dict[str, Any]:
        """Train, write the final outputs and return the summary. ``resume_from_checkpoint`` is Trainer's: True continues the run
        in output_dir from its newest checkpoint that reads (as ``GRPOConfig(resume=True)``), a path from that checkpoint of it."""
        cfg, run_log, cb = self.cfg, self.run_log, self.callbacks
        start = time.time()
        plan = (f"{cfg.prompts_per_step} prompts x {cfg.num_generations} completions on {self.accelerator.num_processes} process(es)"
                f"{f', {cfg.steps_per_round} steps a round' if cfg.steps_per_round > 1 else ''} -> {self.output_dir}")
        given = resume_from_checkpoint not in (None, False)  # Trainer's False means None. Known now: does the run resume output_dir?
        check_run_dir(self.output_dir, markers=RUN_MARKERS, resume=given or cfg.resume, overwrite=cfg.overwrite, names=self.option_names)
        if given:
            self.resume_from, self.resume_state = self._resume(resume_from_checkpoint, self.accelerator.unwrap_model(self.model))
        if self.resume_from is not None:
            self._restore()
            if self.finished and (self.output_dir / "summary.json").is_file():  # else the run stopped before its final outputs
                self.log(nothing_to_do(cfg, self.resume_from, self.step, self.sampler.completions_sampled))
                return json.loads((self.output_dir / "summary.json").read_text()) if self.is_main else {}
            if self.is_main:  # the rows after the checkpoint are produced again
                run_log.metrics.truncate_after(self.step)
                run_log.completions_log.truncate_after(self.step)
            # initial_eval, from the checkpoint, is what the run measured before its first step: it is not measured again.
            self.log(f"Resumed from {self.resume_from}: continuing from step {self.step} to step {cfg.max_steps}, {plan}")
        cb.at(self.step, self.sampler.prompts_consumed, self.num_tokens)
        cb.train_begin(read_jsonl(run_log.metrics.path) if run_log.metrics.path.is_file() else [])
        if self.resume_from is None and cfg.evaluates:
            self.initial_eval = self.evaluate()
            cb.evaluated(self.initial_eval)
            if self.is_main:  # the others' evaluate() is empty
                self.log(f"Initial held-out {run_log.scores_text(self.initial_eval)} on {len(self.eval_rows)} prompts; "
                         f"training {cfg.max_steps} steps of {plan}")
        elif self.resume_from is None:
            self.log(f"No held-out evaluation (eval_strategy no); training {cfg.max_steps} steps of {plan}")
        if self.is_main:
            run_log.tracker = start_tracker(cfg.report_to, self.output_dir, run_config(cfg, self.reward_specs, self.builtin_data),
                                            resume_step=self.step if self.resume_from is not None else None, name=cfg.run_name)
        last_eval = dict(self.initial_eval or {})
        bar = tqdm(total=cfg.max_steps, initial=self.step, desc="grpo", unit="step", dynamic_ncols=True,
                   disable=not self.is_main or bool(cfg.disable_tqdm))
        try:
            with StopSignals() as stop:
                signum, save = None, False
                while not (self.finished or cb.control.should_training_stop):
                    last_eval = self._train_step(last_eval, bar)
                    # Read once a step: a signal arriving during the save below waits for the next one. Any process's
                    # signal stops them all at the same step. A save (or stop) asked for inside a round waits for its end, so
                    # that a resumed run starts a round as this one does; the last step is saved wherever it falls.
                    signum = signum or int(dist.max_over_processes(self.accelerator, float(stop.requested or 0))) or None
                    save = save or cb.control.should_save
                    assert self.round is not None
                    if (signum is not None or save) and (self.round.done or self.finished or cb.control.should_training_stop):
                        checkpoint, save = self._checkpoint(), False
                        cb.event("on_save")
                        if signum is not None:
                            raise TrainingInterrupted(signum, self.step, checkpoint)
        finally:
            bar.close()  # so an error message starts on a line of its own
        if cb.stopped_early:
            self.log(f"A callback stopped the run after step {self.step} of {cfg.max_steps} (control.should_training_stop)")
        return self._finish(time.time() - start)

    def _train_step(self, last_eval: dict[str, float], bar: Any) -> dict[str, float]:
        """One optimizer step (a new round sampled first where the last is done), its metrics and logs; the latest held-out scores."""
        cfg, run_log, device, cb = self.cfg, self.run_log, self.accelerator.device, self.callbacks
        t0 = time.time()
        cb.event("on_step_begin")
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)  # so memory/peak_mb is this step's
        epoch_before = self.sampler.prompts_consumed // len(self.data["train"])
        if self.round is None or self.round.done:
            rollout, batch = self.generate_and_score()
            self.round = Round(rollout, batch, self.updater, parts=cfg.parts_per_round, iterations=cfg.num_iterations)
            self.num_tokens += int(batch["num_tokens"])
        rnd, part = self.round, self.round.next()
        losses = self.optimize(part.rollout, part.advantages, part.shards, old=part.old, ref=part.ref)
        self.step += 1
        row = run_log.step_metrics(rnd.batch if rnd.first else None, losses, step=self.step, completions_sampled=self.sampler.completions_sampled,
                                   num_tokens=self.num_tokens, epoch=self.sampler.prompts_consumed / len(self.data['train']),
                                   step_time=time.time() - t0, peak_mb=dist.max_over_processes(self.accelerator, peak_memory_mb(device)))
        # What to do after the step (evaluate, log, save, stop): the schedule, then what the callbacks make of it.
        cb.at(self.step, self.sampler.prompts_consumed, self.num_tokens)
        cb.step_end(epoch_before=epoch_before, last=self.finished)
        if cb.control.should_evaluate:
            last_eval = self.evaluate()
            row.update({f"eval/{k}": v for k, v in last_eval.items()})
            cb.evaluated(last_eval)
        run_log.add(row)
        if cb.control.should_log:
            run_log.write_metrics(self.step)  # on_log, through run_log.on_write
        if self.is_main:  # a round's completions once each: printed at a logging step, logged every log_completions_steps
            run_log.round_completions(rnd, self.step, printing=cb.control.should_log, finished=self.finished)
        self.updater.check_nonfinite(self.step, self.output_dir)
        bar.update(1)
        bar.set_postfix(**run_log.progress(row, last_eval))
        return last_eval

    def _finish(self, wall_seconds: float) -> dict[str, Any]:
        """Save final/, summary.json and the plot, end the tracker's run, and call on_train_end (the others return {})."""
        # Sharded parameters are assembled on the main process (a collective: every process calls it).
        state_dict = fsdp.full_state_dict(self.model) if self.sharded else None
        summary = self._write_final(wall_seconds, state_dict) if self.is_main else {}
        self.accelerator.wait_for_everyone()
        self.run_log.tracker.finish()
        self.callbacks.train_end(self.model)
        return summary

    def _write_final(self, wall_seconds: float, state_dict: dict[str, torch.Tensor] | None) -> dict[str, Any]:
        cfg, rows = self.cfg, read_jsonl(self.output_dir / "metrics.jsonl")
        # The last step's held-out scores (a step a callback stopped the run after may have none yet).
        final_eval = RunLog.last_scores([r for r in rows if r["step"] == self.step]) or (self.evaluate() if cfg.evaluates else None)
        # Training is over, so an adapter is merged in place (no copy): the trained model is then a plain model, as final/ holds it.
        self.model = save_policy(self.accelerator.unwrap_model(self.model), self.tokenizer, self.output_dir / "final",
                                 merge=cfg.use_peft and cfg.merge_adapter_on_save, state_dict=state_dict, in_place=True)
        summary = {
            "initial_eval": self.initial_eval, "final_eval": final_eval, "steps": self.step, "stopped_early": self.callbacks.stopped_early,
            "completions_sampled": self.sampler.completions_sampled, "num_tokens": self.num_tokens,
            "wall_seconds": round(wall_seconds, 2), "num_eval_prompts": len(self.eval_rows),
            "model": self.model_path, "rewards": self.rewards.names, "data": self.data_name, "headline": self.run_log.headline_metric,
            "config": run_config(cfg, self.reward_specs, self.builtin_data),
        }
        self.run_log.write_summary(summary, rows, f"GRPO on {self.data_name}, seed {cfg.seed}")
        return summary
