"""Every option grpo-lm's GRPOConfig shares with TRL's has TRL's default, but for the exceptions listed with their reasons;
the built-in tasks keep their tuned values through their preset, from the command line and from Python alike."""

from __future__ import annotations

import dataclasses

import pytest

from grpo_lm.argparsing import parse_args
from grpo_lm.config import GRPOConfig
from grpo_lm.presets import BUILTIN_PRESET
from grpo_lm.trl_options import TRL_DEFAULT_EXCEPTIONS, UNIMPLEMENTED


def default(f: dataclasses.Field) -> object:
    return f.default_factory() if f.default is dataclasses.MISSING else f.default  # type: ignore[misc]


def test_every_shared_option_has_trls_default():
    trl = pytest.importorskip("trl")
    theirs = {f.name: default(f) for f in dataclasses.fields(trl.GRPOConfig) if f.init}
    ours = {f.name: default(f) for f in dataclasses.fields(GRPOConfig) if f.init}
    shared = sorted(set(theirs) & set(ours))
    assert len(shared) > 40  # the list is read off TRL's fields, not written here
    different = {name: (theirs[name], ours[name]) for name in shared if theirs[name] != ours[name]}
    assert set(different) == set(TRL_DEFAULT_EXCEPTIONS), different
    for name in ("learning_rate", "max_completion_length", "loss_type", "lr_scheduler_type", "warmup_steps", "seed", "max_steps",
                 "num_train_epochs", "num_generations", "per_device_train_batch_size", "logging_steps", "save_steps",
                 "save_total_limit", "temperature", "eval_strategy", "eval_steps", "use_bias_correction_kl",
                 "steps_per_generation", "generation_batch_size", "num_generations_eval"):
        assert name in shared and name not in different, name
    # The options grpo-lm does not implement are listed at TRL's defaults, and none of them is also a field here.
    assert not set(UNIMPLEMENTED) & set(ours)
    assert all(theirs[name] == value for name, value in UNIMPLEMENTED.items() if name in theirs)


def test_exceptions_have_reasons():
    assert TRL_DEFAULT_EXCEPTIONS and all(len(reason) > 30 for reason in TRL_DEFAULT_EXCEPTIONS.values())
    assert set(TRL_DEFAULT_EXCEPTIONS) <= {f.name for f in dataclasses.fields(GRPOConfig)}


def test_no_prompt_cap_and_no_evaluation_by_default():
    cfg = GRPOConfig()
    assert cfg.max_prompt_length is None and cfg.eval_strategy == "no" and not cfg.evaluates
    assert GRPOConfig(num_eval_prompts=10).evaluates and GRPOConfig(eval_strategy="epoch").evaluates
    assert GRPOConfig(eval_strategy="steps", logging_steps=5).eval_interval() == 5  # TRL: unset eval_steps is logging_steps
    assert GRPOConfig(eval_strategy="steps", eval_steps=0.25, max_steps=10).eval_interval() == 3  # a fraction of max_steps


def test_the_builtin_preset_from_the_command_line_and_from_python():
    cli = parse_args(GRPOConfig, [], "grpo-lm train", "")
    for name, value in BUILTIN_PRESET:
        assert getattr(cli, name) == value, name
    assert cli == parse_args(GRPOConfig, ["--config", "configs/addition.yaml"], "grpo-lm train", "")  # the default, written out
    api = GRPOConfig()
    api.apply_presets()  # what GRPOTrainer does when the data is a built-in task
    assert api == cli
    given = GRPOConfig(learning_rate=3e-4, per_device_train_batch_size=32, num_train_epochs=1.0)
    given.apply_presets()
    # A value given is kept, and the preset leaves alone what a given TRL option decides (batch size, epochs).
    assert (given.learning_rate, given.prompts_per_step, given.max_steps, given.loss_type) == (3e-4, 4, -1, "grpo")
    assert parse_args(GRPOConfig, ["--dataset_name", "data.jsonl"], "grpo-lm train", "").learning_rate == 1e-6  # no preset


def test_per_device_batch_and_prompts_per_step():
    assert GRPOConfig().prompts_per_step == 1  # TRL's 8 completions of G 8: one prompt a step
    assert GRPOConfig(prompts_per_step=4, num_generations=4).per_device_train_batch_size == 16
    from grpo_lm.errors import ConfigError

    with pytest.raises(ConfigError, match="per_device_train_batch_size"):
        GRPOConfig(prompts_per_step=4, per_device_train_batch_size=8)
