"""Options: one set of names for YAML and flags, docstrings as --help, one-line errors."""

import dataclasses

import pytest

from grpo_lm.argparsing import field_docs, parse_args
from grpo_lm.cli import main
from grpo_lm.config import EvalConfig, GenerateConfig, GRPOConfig
from grpo_lm.errors import ConfigError


def parse(argv):
    return parse_args(GRPOConfig, argv, "grpo-lm train", "")


@pytest.mark.parametrize("cls", [GRPOConfig, EvalConfig, GenerateConfig])
def test_every_field_has_a_docstring(cls):
    docs = field_docs(cls)
    missing = [f.name for f in dataclasses.fields(cls) if not docs.get(f.name)]
    assert missing == []


def test_defaults_then_yaml_then_flags(tmp_path):
    cfg_file = tmp_path / "c.yaml"
    cfg_file.write_text("learning_rate: 3.0e-4\nnum_generations: 4\nreward_funcs: [exact_match, char_credit]\nbeta: 0.04\n")
    cfg = parse(["--config", str(cfg_file), "--num_generations", "6", "--unbiased_std", "--epsilon_high", "0.28"])
    assert cfg.learning_rate == 3e-4 and cfg.beta == 0.04  # from YAML
    assert cfg.num_generations == 6  # flag beats YAML
    assert cfg.unbiased_std is True and cfg.epsilon_high == 0.28
    assert cfg.reward_funcs == ["exact_match", "char_credit"]
    assert cfg.max_steps == GRPOConfig().max_steps  # default kept
    assert parse(["--reward_funcs", "exact_match,char_credit", "--reward_weights", "1,0.5"]).reward_weights == [1.0, 0.5]
    assert parse(["--epsilon_high", "null"]).epsilon_high is None


@pytest.mark.parametrize(
    "argv, yaml_text, message",
    [
        (["--num_generation", "4"], None, "unknown option 'num_generation'; did you mean 'num_generations'?"),
        ([], "learning_rte: 1.0\n", "unknown option 'learning_rte'; did you mean 'learning_rate'?"),
        ([], "beta: [1, 2\n", "malformed YAML at line"),
        ([], "- a\n- b\n", "expected a mapping"),
        (["--num_generations", "1"], None, "num_generations: a group needs at least 2"),
        (["--learning_rate", "-1e-3"], None, "learning_rate: must be > 0"),
        (["--epsilon", "0"], None, "epsilon: must be > 0"),
        (["--num_generations", "four"], None, "num_generations: expected int, got 'four'"),
        (["--loss_type", "bnpo"], None, "loss_type: must be one of grpo, dapo, dr_grpo"),
        (["--unbiased_std", "maybe"], None, "unbiased_std: expected true or false"),
        (["--reward_funcs", "a,b", "--reward_weights", "1"], None, "reward_weights: 1 weights for 2 reward_funcs"),
        (["--config", "nope.yaml"], None, "no such file 'nope.yaml'"),
    ],
)
def test_bad_input_names_the_field(tmp_path, argv, yaml_text, message):
    if yaml_text is not None:
        path = tmp_path / "bad.yaml"
        path.write_text(yaml_text)
        argv = ["--config", str(path), *argv]
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("?", r"\?")):
        parse(argv)


def test_cli_prints_one_line_and_exits_2(capsys, tmp_path):
    assert main(["train", "--num_generation", "4"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "did you mean 'num_generations'" in err and "Traceback" not in err
    assert main(["nonsense"]) == 2
    out = tmp_path / "run"
    assert main(["train", "--reward_funcs", "no_such_reward", "--output_dir", str(out)]) == 2
    assert "unknown reward function 'no_such_reward'; known: char_credit, exact_match, format_regex" in capsys.readouterr().err
    assert not out.exists()  # refused before anything was written


def test_help_shows_docstrings(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["train", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "G: completions sampled per prompt" in out and "default: 8" in out


def test_committed_presets_parse_and_addition_is_the_default():
    from pathlib import Path

    presets = sorted(Path(__file__).parent.parent.joinpath("configs").glob("*.yaml"))
    assert presets
    for path in presets:
        parse(["--config", str(path)])
    assert parse(["--config", str(presets[0].parent / "addition.yaml")]) == GRPOConfig()
