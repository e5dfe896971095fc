"""``--help`` as a user reads it: options in sections, each command listing only the options it reads.

The commands run through ``grpo_lm.cli.main``, the console script's entry point, in this process:
a console script per call costs 5-15 s of imports on a loaded 2-core machine.
"""

from __future__ import annotations

import dataclasses
import re

import pytest

from grpo_lm.argparsing import field_sections
from grpo_lm.classic.config import ClassicConfig
from grpo_lm.cli import main
from grpo_lm.config import GRPOConfig
from grpo_lm.inference_config import EvalConfig, GenerateConfig

CONFIGS = {"train": GRPOConfig, "eval": EvalConfig, "generate": GenerateConfig, "classic": ClassicConfig}


def help_sections(command: str, capsys: pytest.CaptureFixture[str]) -> dict[str, list[str]]:
    """``grpo-lm COMMAND --help``: each section title with the options listed under it, in order."""
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert text.splitlines()[0] == f"usage: grpo-lm {command} [-h] [--config FILE.yaml] [--OPTION VALUE ...]"
    sections: dict[str, list[str]] = {}
    title = ""
    for line in text.splitlines():
        if re.match(r"^\S.*:$", line):
            title = line[:-1]
            sections[title] = []
        elif m := re.match(r"^  --(\w+)", line):
            sections[title].append(m.group(1))
    return sections


@pytest.mark.parametrize("cls", CONFIGS.values(), ids=CONFIGS)
def test_every_option_is_in_a_section(cls):
    sections = field_sections(cls)
    assert [f.name for f in dataclasses.fields(cls) if f.name not in sections] == []


def test_train_help_lists_every_option_once_in_its_section(capsys):
    sections = help_sections("train", capsys)
    assert list(sections) == ["options", "model, device and seed", "built-in model (builtin:tiny)", "data", "completion and prompt lengths",
                              "rewards and evaluation", "sampling", "algorithm: TRL's loss variants, masks and entropy bonus",
                              "optimisation", "outputs, evaluation and logging", "groups and batch", "multi-turn environments",
                              "algorithm: advantages, loss and clipping", "memory and speed", "LoRA (peft)", "training length"]
    listed = [name for names in sections.values() for name in names]
    assert sorted(listed) == sorted(["config", *(f.name for f in dataclasses.fields(GRPOConfig))])
    assert {"learning_rate", "adam_beta1", "warmup_steps"} <= set(sections["optimisation"])
    assert {"loss_type", "epsilon", "beta", "scale_rewards"} <= set(sections["algorithm: advantages, loss and clipping"])
    assert {"reward_funcs", "reward_weights", "reward_kwargs"} <= set(sections["rewards and evaluation"])
    assert {"bf16", "micro_batch_size", "gradient_checkpointing"} <= set(sections["memory and speed"])


@pytest.mark.parametrize("command", ["eval", "generate"])
def test_eval_and_generate_list_only_the_options_they_read(command, capsys):
    listed = {name for names in help_sections(command, capsys).values() for name in names}
    assert listed == {"config", *(f.name for f in dataclasses.fields(CONFIGS[command]))}
    training_only = {f.name for f in dataclasses.fields(GRPOConfig)} - {f.name for f in dataclasses.fields(CONFIGS[command])}
    assert {"learning_rate", "num_generations", "output_dir", "beta"} <= training_only
    if command == "generate":  # it scores nothing and shows num_prompts prompts, so no rewards and no evaluation size
        assert {"reward_funcs", "reward_weights", "reward_kwargs", "num_eval_prompts"} <= training_only
    else:  # greedy, so no sampling options
        assert {"temperature", "top_p", "top_k"} <= training_only
        assert {"reward_funcs", "num_eval_prompts", "output_json"} <= listed


def test_generate_refuses_an_option_it_does_not_read(capsys):
    assert main(["generate", "--reward_funcs", "exact_match"]) == 2
    assert capsys.readouterr().err == ("grpo-lm generate: error: command line: unknown option 'reward_funcs'; "
                                       "run with --help to list the options\n")


def test_classic_help_is_in_sections(capsys):
    sections = help_sections("classic", capsys)
    assert list(sections) == ["options", "environment and algorithm", "returns and group advantages", "PPO and the critic",
                              "policy and optimisation", "run and outputs"]
    assert {"num_envs", "num_steps", "gae_lambda", "vf_coef"} <= set(sections["PPO and the critic"])
    assert sorted(n for names in sections.values() for n in names) == sorted(["config", *(f.name for f in dataclasses.fields(ClassicConfig))])


def test_generate_samples_by_its_seed(tiny_model_dir, capsys):
    """generate lists seed, so a sampled run is reproducible by it."""
    def sampled(seed: int) -> list[str]:
        assert main(["generate", "--model_name_or_path", str(tiny_model_dir), "--prompts", "1+1=", "--num_samples", "6",
                     "--max_completion_length", "6", "--seed", str(seed)]) == 0
        return capsys.readouterr().out.splitlines()

    first = sampled(3)
    assert len(first) == 6 and len(set(first)) > 1  # sampled, not greedy
    assert sampled(3) == first
    assert sampled(4) != first
