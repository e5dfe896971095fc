"""What a TRL script past the quickstart uses of transformers' Trainer: ``callbacks=`` (the events in order, the control flags,
a callback that raises), ``train(resume_from_checkpoint=...)``, ``save_model``, ``state.log_history``, ``trainer.model``,
``optimizers=``, and running the same script into the same output_dir again."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from support import OLD_DEFAULTS, quiet, snapshot
from transformers import AutoModelForCausalLM, TrainerCallback, TrainerControl, TrainerState

from grpo_lm.checkpoints import list_checkpoints
from grpo_lm.config import GRPOConfig
from grpo_lm.errors import CallbackError, ConfigError
from grpo_lm.lm.trainer import GRPOTrainer
from grpo_lm.lm.trl_arguments import optimizers_argument
from grpo_lm.outputs import read_jsonl

MEASURED = {"step_time", "memory/peak_mb"}  # what the machine measures differs run to run


def near_two(completions, **kwargs):
    """-|len - 2| / 4: completions' lengths differ within a group, so every update moves the weights."""
    return [-abs(len(c) - 2) / 4 for c in completions]


def config(out: Path, data: Path, **overrides) -> GRPOConfig:
    """Four steps of 4 prompts x 4 completions, evaluated and saved every 2 steps, a row a step."""
    base = {**OLD_DEFAULTS, **dict(dataset_name=str(data), output_dir=str(out), num_generations=4, prompts_per_step=4, max_completion_length=4,
                                   max_steps=4, num_eval_prompts=4, eval_strategy="steps", eval_steps=2, save_steps=2,
                                   log_completions_steps=0, learning_rate=3e-3, warmup_steps=0)}
    return GRPOConfig(**{**base, **overrides})


def trainer(model_dir: Path, data: Path, out: Path, callbacks=None, model=None, **overrides) -> GRPOTrainer:
    return GRPOTrainer(model=model if model is not None else str(model_dir), reward_funcs=near_two, args=config(out, data, **overrides),
                       callbacks=callbacks, log=quiet)


def assert_rows_match(reference: list[dict], rows: list[dict]) -> None:
    assert [r["step"] for r in rows] == [r["step"] for r in reference]
    for ra, rb in zip(reference, rows):
        assert ra.keys() == rb.keys()
        for name in ra.keys() - MEASURED:
            assert (ra[name] is None and rb[name] is None) or ra[name] == pytest.approx(rb[name], rel=1e-5, abs=1e-6), (ra["step"], name)


def assert_same_weights(a: Path, b: Path) -> None:
    wa, wb = load_file(a / "model.safetensors"), load_file(b / "model.safetensors")
    assert wa.keys() == wb.keys() and all(torch.allclose(wa[k], wb[k], atol=1e-6) for k in wa)


class Recorder(TrainerCallback):
    """Every event with the step it came at, and what Trainer passes beside the state."""

    def __init__(self):
        self.events: list[tuple[str, int]] = []
        self.seen: dict[str, object] = {}

    def _note(self, name, args, state, control, **kwargs):
        assert isinstance(state, TrainerState) and isinstance(control, TrainerControl)
        assert {"model", "processing_class", "optimizer", "lr_scheduler", "train_dataloader", "eval_dataloader"} <= set(kwargs)
        self.events.append((name, state.global_step))
        self.seen.setdefault(name, {"args": args, "state": state, **kwargs})

    def on_init_end(self, args, state, control, **kwargs):
        self._note("init_end", args, state, control, **kwargs)

    def on_train_begin(self, args, state, control, **kwargs):
        self._note("train_begin", args, state, control, **kwargs)

    def on_step_begin(self, args, state, control, **kwargs):
        self._note("step_begin", args, state, control, **kwargs)

    def on_step_end(self, args, state, control, **kwargs):
        self._note("step_end", args, state, control, **kwargs)
        self.seen.setdefault(f"flags@{state.global_step}", (control.should_log, control.should_evaluate, control.should_save,
                                                             control.should_training_stop))

    def on_evaluate(self, args, state, control, metrics=None, **kwargs):
        self._note("evaluate", args, state, control, **kwargs)
        self.seen.setdefault("metrics", metrics)

    def on_log(self, args, state, control, logs=None, **kwargs):
        self._note("log", args, state, control, **kwargs)
        self.seen.setdefault("logs", dict(logs))

    def on_save(self, args, state, control, **kwargs):
        self._note("save", args, state, control, **kwargs)

    def on_train_end(self, args, state, control, **kwargs):
        self._note("train_end", args, state, control, **kwargs)


class StopAt(TrainerCallback):
    step = 3

    def on_step_end(self, args, state, control, **kwargs):
        if state.global_step == self.step:
            control.should_training_stop = True


class StopAt2(StopAt):
    step = 2


class Boom(TrainerCallback):
    def on_step_end(self, args, state, control, **kwargs):
        if state.global_step == 3:
            raise ValueError("boom\nand a second line")


@pytest.fixture(scope="module")
def straight(tiny_model_dir, sevens_jsonl, tmp_path_factory):
    """A straight 4-step run with a Recorder, and its trainer."""
    recorder = Recorder()
    run = trainer(tiny_model_dir, sevens_jsonl, tmp_path_factory.mktemp("straight") / "run", callbacks=[recorder])
    summary = run.train()
    return run, recorder, summary


def test_every_event_in_trainers_order_with_trainers_arguments(straight):
    run, recorder, summary = straight
    out = run.output_dir
    steps = [("step_begin", 0), ("step_end", 1), ("log", 1),
             ("step_begin", 1), ("step_end", 2), ("evaluate", 2), ("log", 2), ("save", 2),
             ("step_begin", 2), ("step_end", 3), ("log", 3),
             ("step_begin", 3), ("step_end", 4), ("evaluate", 4), ("log", 4), ("save", 4)]
    assert recorder.events == [("init_end", 0), ("train_begin", 0), ("evaluate", 0), *steps, ("train_end", 4)]
    # The schedule, as Trainer's DefaultFlowCallback sets it before on_step_end: (log, evaluate, save, stop).
    assert [recorder.seen[f"flags@{s}"] for s in (1, 2, 4)] == [(True, False, False, False), (True, True, True, False), (True, True, True, True)]
    begin = recorder.seen["train_begin"]
    args, state = begin["args"], begin["state"]
    assert (args.output_dir, args.logging_steps, args.save_steps, args.eval_strategy, args.max_steps) == (str(out), 1, 2, "steps", 4)
    assert (args.save_strategy, args.logging_first_step, args.process_index, args.should_save) == ("steps", False, 0, True)  # TRL's defaults
    assert (state.max_steps, state.logging_steps, state.eval_steps, state.save_steps, state.is_world_process_zero) == (4, 1, 2, 2, True)
    train = len(run.data["train"])
    assert state.num_train_epochs == 1 and state.epoch == 16 / train  # the state as it is now, after 4 steps of 4 prompts
    assert begin["model"] is run.updater.model and begin["optimizer"] is run.updater.optimizer
    assert begin["lr_scheduler"] is run.updater.scheduler and begin["processing_class"] is run.tokenizer
    assert set(recorder.seen["metrics"]) == {"eval_accuracy", "eval_reward_mean", "eval_rewards/near_two/mean"}  # Trainer's eval_ prefix
    rows = read_jsonl(out / "metrics.jsonl")
    assert recorder.seen["logs"] == {k: v for k, v in rows[0].items() if k != "step"}
    assert recorder.seen["train_end"]["model"] is run.model
    with pytest.raises(AttributeError, match="read-only in a callback"):
        args.learning_rate = 1.0
    assert summary["stopped_early"] is False


def test_log_history_save_model_and_the_trained_model(straight, tmp_path):
    run, _, _ = straight
    out = run.output_dir
    assert isinstance(run.state, TrainerState) and run.state.global_step == 4
    assert run.state.log_history == read_jsonl(out / "metrics.jsonl") and [r["step"] for r in run.state.log_history] == [1, 2, 3, 4]
    run.save_model(str(tmp_path / "saved"))
    assert_same_weights(out / "final", tmp_path / "saved")
    assert (tmp_path / "saved" / "tokenizer_config.json").is_file()
    final = load_file(out / "final" / "model.safetensors")
    trained = run.model.state_dict()
    assert all(torch.equal(final[k], trained[k]) for k in final)


def test_should_training_stop_ends_the_run_after_that_step_as_a_last_step(tiny_model_dir, sevens_jsonl, tmp_path):
    out = tmp_path / "run"
    lines: list[str] = []
    run = GRPOTrainer(model=str(tiny_model_dir), reward_funcs=near_two, args=config(out, sevens_jsonl), callbacks=[StopAt], log=lines.append)
    summary = run.train()  # a class, as Trainer takes it
    assert summary["steps"] == 3 and summary["stopped_early"] is True
    assert "A callback stopped the run after step 3 of 4 (control.should_training_stop)" in lines
    rows = read_jsonl(out / "metrics.jsonl")
    assert [r["step"] for r in rows] == [1, 2, 3]
    # Step 3 is saved and evaluated as a last step is, and final/ and summary.json are written.
    assert [p.name for p in list_checkpoints(out)] == ["checkpoint-2", "checkpoint-3"]
    assert summary["final_eval"] == {k[len("eval/"):]: v for k, v in rows[-1].items() if k.startswith("eval/")} != {}
    assert json.loads((out / "summary.json").read_text())["stopped_early"] is True
    AutoModelForCausalLM.from_pretrained(out / "final")


class Steer(TrainerCallback):
    """Step 1 logged, step 2's checkpoint cancelled, step 3 evaluated and saved: none of them the schedule's."""

    def on_step_end(self, args, state, control, **kwargs):
        if state.global_step == 1:
            control.should_log = True
        if state.global_step == 2:
            control.should_save = False
        if state.global_step == 3:
            control.should_evaluate = control.should_save = True


def test_should_log_save_and_evaluate_set_by_a_callback_do_it_at_that_step(tiny_model_dir, sevens_jsonl, tmp_path):
    out = tmp_path / "run"
    summary = trainer(tiny_model_dir, sevens_jsonl, out, callbacks=[Steer()], logging_steps=4, save_total_limit=None).train()
    rows = read_jsonl(out / "metrics.jsonl")
    assert [r["step"] for r in rows] == [1, 2, 3, 4]  # 1 asked for, 2 and 4 evaluated, 3 evaluated and saved
    assert [any(k.startswith("eval/") for k in r) for r in rows] == [False, True, True, True]
    assert [p.name for p in list_checkpoints(out)] == ["checkpoint-3", "checkpoint-4"] and summary["stopped_early"] is False
    with pytest.raises(ConfigError, match=r"^should_evaluate: a callback asked for an evaluation at step 3, but the run has no held-out"):
        trainer(tiny_model_dir, sevens_jsonl, tmp_path / "no_eval", callbacks=[Steer()], eval_strategy="no", num_eval_prompts=None).train()


def test_resume_from_checkpoint_true_and_a_path_match_the_straight_run(straight, tiny_model_dir, sevens_jsonl, tmp_path):
    run, _, _ = straight
    reference = read_jsonl(run.output_dir / "metrics.jsonl")
    # Stopped by a callback after step 2, then the same script with train(resume_from_checkpoint=True).
    out = tmp_path / "stopped"
    assert trainer(tiny_model_dir, sevens_jsonl, out, callbacks=[StopAt2()]).train()["steps"] == 2
    lines: list[str] = []
    resumed = GRPOTrainer(model=str(tiny_model_dir), reward_funcs=near_two, args=config(out, sevens_jsonl), log=lines.append)
    summary = resumed.train(resume_from_checkpoint=True)
    assert any(line.startswith(f"Resumed from {out}/checkpoint-2: continuing from step 2 to step 4") for line in lines)
    assert summary["steps"] == 4 and summary["stopped_early"] is False
    assert_rows_match(reference, read_jsonl(out / "metrics.jsonl"))
    assert resumed.state.log_history == read_jsonl(out / "metrics.jsonl")  # the rows before the checkpoint too, as Trainer's
    assert_same_weights(run.output_dir / "final", out / "final")

    # A finished run from its checkpoint-2 by path: steps 3 and 4 again, as before.
    copy = Path(shutil.copytree(run.output_dir, tmp_path / "copy"))
    lines.clear()
    GRPOTrainer(model=str(tiny_model_dir), reward_funcs=near_two, args=config(copy, sevens_jsonl),
                log=lines.append).train(resume_from_checkpoint=str(copy / "checkpoint-2"))
    assert any(line.startswith(f"Resumed from {copy}/checkpoint-2: continuing from step 2 to step 4") for line in lines)
    assert_rows_match(reference, read_jsonl(copy / "metrics.jsonl"))
    assert_same_weights(run.output_dir / "final", copy / "final")


@pytest.mark.parametrize("name, message", [
    ("checkpoint-9", "resume_from_checkpoint: '{o}/checkpoint-9' is not a checkpoint-<step> directory"),
    ("final", "resume_from_checkpoint: '{o}/final' is not a checkpoint-<step> directory"),
    ("elsewhere", "resume_from_checkpoint: '{t}/elsewhere/checkpoint-2' is not a checkpoint of output_dir '{o}'"),
    ("torn", "resume_from_checkpoint: '{o}/checkpoint-2/trainer_state.pt' is missing; give another checkpoint, or True for the newest"),
])
def test_a_bad_resume_path_is_one_line_naming_it_and_touches_nothing(name, message, straight, tiny_model_dir, sevens_jsonl, tmp_path):
    out = Path(shutil.copytree(straight[0].output_dir, tmp_path / "run"))
    path = out / name
    if name == "elsewhere":
        path = Path(shutil.copytree(out / "checkpoint-2", tmp_path / "elsewhere" / "checkpoint-2"))
    if name == "torn":
        path = out / "checkpoint-2"
        (path / "trainer_state.pt").unlink()
    before = snapshot(out)
    run = trainer(tiny_model_dir, sevens_jsonl, out)
    with pytest.raises(ConfigError) as info:
        run.train(resume_from_checkpoint=str(path))
    assert str(info.value).startswith(message.format(o=out, t=tmp_path)) and "\n" not in str(info.value)
    assert snapshot(out) == before


def test_a_callback_that_raises_stops_the_run_in_one_line_naming_it(tiny_model_dir, sevens_jsonl, tmp_path):
    out = tmp_path / "run"
    with pytest.raises(CallbackError) as info:
        trainer(tiny_model_dir, sevens_jsonl, out, callbacks=[Recorder(), Boom()]).train()
    assert str(info.value) == (f"callback Boom.on_step_end raised ValueError: boom at step 3, so the run stopped; "
                               f"{out}/checkpoint-2 is intact")
    assert isinstance(info.value, ConfigError)  # the CLI's exit 2, one line
    assert [p.name for p in list_checkpoints(out)] == ["checkpoint-2"] and not (out / "final").exists()
    AutoModelForCausalLM.from_pretrained(out / "checkpoint-2" / "model")
    with pytest.raises(ConfigError, match=r"^callbacks: expected transformers.TrainerCallback instances or classes, got 3$"):
        trainer(tiny_model_dir, sevens_jsonl, tmp_path / "other", callbacks=[3])
    assert not (tmp_path / "other").exists()


def test_the_same_script_into_the_same_output_dir_is_refused_naming_the_python_arguments(straight, tiny_model_dir, sevens_jsonl, tmp_path):
    out = Path(shutil.copytree(straight[0].output_dir, tmp_path / "run"))
    before = snapshot(out)
    run = trainer(tiny_model_dir, sevens_jsonl, out)  # built: train() may yet be told to resume
    with pytest.raises(ConfigError) as info:
        run.train()
    assert str(info.value) == (f"output_dir: '{out}' already holds a run; pass GRPOConfig(resume=True) or train(resume_from_checkpoint=True) "
                               "to continue it or GRPOConfig(overwrite=True) to replace it")
    assert snapshot(out) == before
    # GRPOConfig(resume=True) on the finished run: nothing to do, nothing touched.
    assert trainer(tiny_model_dir, sevens_jsonl, out, resume=True).train()["steps"] == 4
    assert snapshot(out) == before


def test_optimizers_a_users_optimizer_and_schedule_train_and_resume(tiny_model_dir, sevens_jsonl, tmp_path):
    def pair(model):
        opt = torch.optim.SGD(model.parameters(), lr=0.2)
        return opt, torch.optim.lr_scheduler.StepLR(opt, step_size=1, gamma=0.5)

    model = AutoModelForCausalLM.from_pretrained(tiny_model_dir)
    opt, sched = pair(model)
    run = GRPOTrainer(model=model, reward_funcs=near_two, args=config(tmp_path / "ref", sevens_jsonl), optimizers=(opt, sched), log=quiet)
    run.train()
    assert run.updater.optimizer is opt and run.updater.scheduler is sched
    reference = read_jsonl(tmp_path / "ref" / "metrics.jsonl")
    assert [r["learning_rate"] for r in reference] == pytest.approx([0.2, 0.1, 0.05, 0.025])  # StepLR's, each update's own (as Trainer)
    # Stopped after step 2, resumed with a fresh pair: the schedule goes on where it was, as the optimizer's state.
    out = tmp_path / "resumed"
    model = AutoModelForCausalLM.from_pretrained(tiny_model_dir)
    GRPOTrainer(model=model, reward_funcs=near_two, args=config(out, sevens_jsonl), optimizers=pair(model), callbacks=[StopAt2], log=quiet).train()
    model = AutoModelForCausalLM.from_pretrained(tiny_model_dir)
    GRPOTrainer(model=model, reward_funcs=near_two, args=config(out, sevens_jsonl), optimizers=pair(model),
                log=quiet).train(resume_from_checkpoint=True)
    assert_rows_match(reference, read_jsonl(out / "metrics.jsonl"))
    # Without a schedule, the config's runs over the user's optimizer.
    model = AutoModelForCausalLM.from_pretrained(tiny_model_dir)
    plain = torch.optim.SGD(model.parameters(), lr=0.2)
    run = GRPOTrainer(model=model, reward_funcs=near_two, args=config(tmp_path / "sgd", sevens_jsonl, max_steps=1, lr_scheduler_type="constant"),
                      optimizers=(plain, None), log=quiet)
    run.train()
    assert run.updater.optimizer is plain and read_jsonl(tmp_path / "sgd" / "metrics.jsonl")[0]["learning_rate"] == 0.2


def test_optimizers_that_cannot_hold_the_trained_parameters_are_refused(tiny_model_dir, sevens_jsonl, tmp_path):
    from peft import LoraConfig

    model = AutoModelForCausalLM.from_pretrained(tiny_model_dir)
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    other = torch.optim.SGD(AutoModelForCausalLM.from_pretrained(tiny_model_dir).parameters(), lr=0.1)
    out = tmp_path / "run"
    cases = [
        (dict(model=str(tiny_model_dir), optimizers=(opt, None)), "the model is given by name and loaded inside the trainer"),
        (dict(model=model, optimizers=(opt, None), peft_config=LoraConfig(r=4, lora_alpha=8, task_type="CAUSAL_LM")),
         "the trainer adds the LoRA adapter, so an optimizer built before cannot hold its parameters"),
        (dict(model=model, optimizers=(other, None)), "the optimizer holds parameters that are not the model's"),
        (dict(model=model, optimizers=(None, torch.optim.lr_scheduler.StepLR(opt, 1))), "optimizers: a scheduler without its optimizer"),
    ]
    for kwargs, message in cases:
        with pytest.raises(ConfigError, match=message):
            GRPOTrainer(reward_funcs=near_two, args=config(out, sevens_jsonl), log=quiet, **kwargs)
    assert not out.exists()
    # fsdp shards the model after the optimizer was built (asked of the check itself: sharding needs a process group).
    with pytest.raises(ConfigError, match="^optimizers: not taken here: fsdp shards the model inside the trainer"):
        optimizers_argument(config(out, sevens_jsonl), (opt, None), model, sharded=True)
    with pytest.raises(ConfigError, match="^optimizers: not taken here: expected a torch.optim.Optimizer, got str"):
        optimizers_argument(config(out, sevens_jsonl), ("adamw", None), model, sharded=False)


def test_lora_save_model_keeps_the_adapter_training_and_the_trained_model_is_the_merged_one(tiny_model_dir, sevens_jsonl, tmp_path):
    from peft import LoraConfig, PeftModel

    run = GRPOTrainer(model=str(tiny_model_dir), reward_funcs=near_two, args=config(tmp_path / "run", sevens_jsonl, max_steps=2),
                      peft_config=LoraConfig(r=4, lora_alpha=8, target_modules=["q_proj", "v_proj"], task_type="CAUSAL_LM"), log=quiet)
    run.save_model(str(tmp_path / "before"))  # merged on a copy: the policy keeps its adapter
    assert isinstance(run.model, PeftModel) and AutoModelForCausalLM.from_pretrained(tmp_path / "before") is not None
    run.train()
    assert not isinstance(run.model, PeftModel)  # merged into the plain model, as final/ holds it
    run.save_model(str(tmp_path / "after"))
    assert_same_weights(tmp_path / "run" / "final", tmp_path / "after")
