"""Options: one set of names for YAML and flags, docstrings as --help, one-line errors."""

import dataclasses
import json
import math
import re
import types
import typing
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from grpo_lm.argparsing import field_docs, parse_args
from grpo_lm.cli import main
from grpo_lm.config import GRPOConfig
from grpo_lm.errors import ConfigError
from grpo_lm.inference_config import EvalConfig, GenerateConfig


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
    assert parse([]).unbiased_std is False and GRPOConfig().unbiased_std is True  # the built-in preset; TRL's nanstd in Python
    assert cfg.learning_rate == 3e-4 and cfg.beta == 0.04  # from YAML
    assert cfg.num_generations == 6  # flag beats YAML
    assert cfg.unbiased_std is True and cfg.epsilon_high == 0.28
    assert cfg.reward_funcs == ["exact_match", "char_credit"]
    assert cfg.max_steps == 800 and GRPOConfig().max_steps == -1  # the built-in task's preset kept; TRL's default in Python
    assert parse(["--reward_funcs", "exact_match,char_credit", "--reward_weights", "1,0.5"]).reward_weights == [1.0, 0.5]
    assert parse(["--epsilon_high", "null"]).epsilon_high is None


def test_a_multi_turn_task_presets_its_episode_lengths_under_yaml_and_flags(tmp_path):
    """Defaults < the task's settings < YAML < flags: `--task tool_addition` alone gets turns long enough for a tool call."""
    preset = parse(["--task", "tool_addition"])
    assert (preset.max_turns, preset.max_completion_length, preset.max_transcript_length) == (3, 32, 96)
    assert (preset.warmstart_learning_rate, parse([]).warmstart_learning_rate) == (3e-4, 1e-3)  # its slow warm start, sped up
    cfg_file = tmp_path / "c.yaml"
    cfg_file.write_text("task: guess_number\nmax_turns: 5\n")
    cfg = parse(["--config", str(cfg_file), "--max_transcript_length", "80"])
    assert (cfg.max_turns, cfg.max_completion_length, cfg.max_transcript_length) == (5, 4, 80)  # YAML, preset, flag
    assert (cfg.beta, cfg.warmstart_target_accuracy) == (0.04, 0.45)  # guess_number's KL term and warm start
    assert parse(["--task", "guess_number", "--beta", "0"]).beta == 0.0 and parse(["--task", "tool_addition"]).beta == 0.0
    assert parse([]).max_completion_length == 8 and GRPOConfig().max_completion_length == 512  # the built-in preset's; TRL's
    own = parse(["--task", "tool_addition", "--dataset_name", "data.jsonl"])
    assert own.max_completion_length == 512  # a dataset is not the task's data, so the task's preset does not apply: TRL's default
    assert parse_args(EvalConfig, ["--task", "tool_addition"], "grpo-lm eval", "").max_completion_length == 32


def test_a_python_config_too_short_for_the_tasks_turns_is_refused_in_one_line(tmp_path):
    from grpo_lm.lm.trainer import GRPOTrainer

    with pytest.raises(ConfigError, match=r"^max_completion_length: 8 is too short for a turn of the tool_addition task, which needs 32 "):
        GRPOTrainer(args=GRPOConfig(task="tool_addition", max_completion_length=8, output_dir=str(tmp_path / "run")), log=lambda *a, **k: None)
    assert not (tmp_path / "run").exists()
    cfg = GRPOConfig(task="tool_addition")
    cfg.apply_presets()  # as the trainer does for a built-in task: a Python config left alone gets the task's lengths
    assert (cfg.max_completion_length, cfg.max_turns, cfg.learning_rate) == (32, 3, 1e-4)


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
        (["--warmstart_learning_rate", "0"], None, "warmstart_learning_rate: must be > 0, got 0"),
        (["--num_generations", "four"], None, "num_generations: expected int, got 'four'"),
        (["--lr_scheduler_type", "inverse_sqrt"], None, "lr_scheduler_type: 'inverse_sqrt' is a TRL variant that grpo-lm does not implement"),
        (["--loss_type", "ppo"], None, "loss_type: must be one of grpo, dapo, dr_grpo"),
        (["--unbiased_std", "maybe"], None, "unbiased_std: expected true or false"),
        (["--reward_funcs", "a,b", "--reward_weights", "1"], None, "reward_weights: 1 weights for 2 reward_funcs"),
        (["--config", "nope.yaml"], None, "no such file 'nope.yaml'"),
        (["--learning_rate", "inf"], None, "learning_rate: expected a finite number, got 'inf'"),
        ([], "epsilon: .nan\n", "epsilon: expected a finite number, got nan"),
        ([], "max_nonfinite_steps: 0\n", "max_nonfinite_steps: must be >= 1, got 0"),
        ([], "gradient_accumulation_steps: 0\n", "gradient_accumulation_steps: must be >= 1, got 0"),  # a divisor: once a ZeroDivisionError
        (["--num_generations", "0"], None, "num_generations: a group needs at least 2 completions, got 0"),
        (["--seed", str(2**32)], None, "seed: must be in [0, 2**32 - 1]"),
        ([], "seed: " + "9" * 5000 + "\n", "malformed YAML: Exceeds the limit"),
        ([], "task: caf\xe9\n".encode("latin-1"), "not UTF-8 text (byte 9); save it as UTF-8"),
        ([""], None, "command line: unexpected argument ''"),
        (["--seed"], None, "command line: argument --seed: expected one argument"),
        ([], '"bad\\nkey": 1\n', "unknown option 'bad\\nkey'"),  # a newline in a key is escaped, so still one line
        (["--min_p", "1.5"], None, "min_p: must be in [0, 1] (or null for none), got 1.5"),
        (["--repetition_penalty", "0"], None, "repetition_penalty: must be > 0 (1.0 is none), got 0.0"),
        ([], "generation_kwargs: {min_p: 2}\n", "min_p: must be in [0, 1]"),  # a key that names an option is checked as that option
        ([], "generation_kwargs: {max_new_tokens: 4}\n", "generation_kwargs: max_new_tokens=4 is not taken here: max_completion_length sets"),
        ([], "generation_kwargs: {num_return_sequences: 2}\n", "generation_kwargs: num_return_sequences=2 is not taken here: num_generations"),
        ([], "generation_kwargs: {do_sample: false}\n", "generation_kwargs: do_sample=False is not taken here"),
        ([], "generation_kwargs: {output_scores: true}\n", "generation_kwargs: output_scores=True is not taken here: it changes what generate"),
        ([], "generation_kwargs: {num_beams: 4}\n", "generation_kwargs: num_beams=4 is not taken here: beam search"),
        ([], "generation_kwargs: {eos_token_id: 3}\n", "generation_kwargs: eos_token_id=3 is not taken here: the rollout sets it"),
        ([], "generation_kwargs: {no_repeat_ngram: 2}\n",
         "generation_kwargs: 'no_repeat_ngram' is not a generate() option (did you mean 'no_repeat_ngram_size'?); remove it"),
    ],
)
def test_bad_input_names_the_field(tmp_path, argv, yaml_text, message):
    if yaml_text is not None:
        path = tmp_path / "bad.yaml"
        path.write_bytes(yaml_text if isinstance(yaml_text, bytes) else yaml_text.encode())
        argv = ["--config", str(path), *argv]
    with pytest.raises(ConfigError, match=re.escape(message)):
        parse(argv)


def test_cli_prints_one_line_and_exits_2(capsys, tmp_path):
    assert main(["train", "--num_generation", "4"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "did you mean 'num_generations'" in err and "Traceback" not in err
    assert main(["nonsense"]) == 2
    out = tmp_path / "run"
    assert main(["train", "--reward_funcs", "no_such_reward", "--output_dir", str(out)]) == 2
    assert ("unknown reward function 'no_such_reward'; accepted: a registered reward function (char_credit, code_tests, exact_match, format_regex"
            in capsys.readouterr().err)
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
    assert parse(["--config", str(presets[0].parent / "addition.yaml")]) == parse([])  # the default preset, written out


# ---------------------------------------------------------------- property: never a traceback ----
FIELD_TYPES = typing.get_type_hints(GRPOConfig)
PRESET = yaml.safe_load((Path(__file__).parent.parent / "configs" / "addition.yaml").read_text())
SCALARS = st.one_of(st.none(), st.booleans(), st.integers(-(2**70), 2**70), st.floats(), st.text(max_size=12),
                    st.sampled_from(["nan", "-inf", "1e400", "-1", "0", "true", "null", "grpo", "none", "1,2", '{"a": 1}', ""]))
VALUES = st.recursive(SCALARS, lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
                      max_leaves=5)
KEYS = st.sampled_from(sorted(FIELD_TYPES)) | st.text(min_size=1, max_size=16).filter(lambda k: k != "help")


def typed(tp) -> st.SearchStrategy:
    """Values of the annotated type, edge cases (NaN, inf, 0, huge) included, so that a mutation often gets past
    coercion and reaches the range and cross-field checks."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        return st.one_of(*(typed(a) for a in args))
    if origin is typing.Literal:
        return st.sampled_from(args)
    if origin is list:
        return st.lists(typed(args[0]), max_size=3)
    if tp is dict:
        return st.dictionaries(st.text(max_size=6), VALUES, max_size=2)
    if tp is type(None):
        return st.none()
    edges = {float: [math.nan, math.inf, -math.inf, 0.0, -0.0, 1e-300, 1e300], int: [0, -1, 1, 2, 2**32, 2**63], bool: [True, False],
             str: ["", " ", "none", "\n"]}[tp]
    plain = {float: st.floats(), int: st.integers(-(2**70), 2**70), bool: st.booleans(), str: st.text(max_size=12)}[tp]
    return st.sampled_from(edges) | plain


# A mutation sets a field to a value of its type, a field to anything, or an unknown key to anything.
MUTATION = st.sampled_from(sorted(FIELD_TYPES)).flatmap(lambda k: st.tuples(st.just(k), typed(FIELD_TYPES[k]))) | st.tuples(KEYS, VALUES)
MUTATIONS = st.lists(MUTATION, max_size=4).map(dict)
PROPERTY = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def conforms(value, tp) -> bool:
    """``value`` is what the annotation ``tp`` promises (a float is also finite)."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        return any(conforms(value, a) for a in args)
    if origin is typing.Literal:
        return value in args
    if origin is list:
        return isinstance(value, list) and all(conforms(v, args[0]) for v in value)
    if tp is type(None):
        return value is None
    if tp is float:
        return isinstance(value, float) and math.isfinite(value)
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, tp)


def parses_or_one_line_error(argv):
    """The property: a config whose every field has its annotated type, or one ConfigError of one line."""
    try:
        cfg = parse(argv)
    except ConfigError as exc:
        assert str(exc) and "\n" not in str(exc)
        return
    assert all(conforms(getattr(cfg, name), tp) for name, tp in FIELD_TYPES.items()), cfg


@PROPERTY
@given(mutations=MUTATIONS)
def test_random_yaml_mutations_never_escape_as_anything_but_configerror(mutations, tmp_path):
    path = tmp_path / "mutated.yaml"
    path.write_text(yaml.safe_dump({**PRESET, **mutations}))
    parses_or_one_line_error(["--config", str(path)])


@PROPERTY
@given(mutations=MUTATIONS, spaced=st.booleans())
def test_random_flag_mutations_never_escape_as_anything_but_configerror(mutations, spaced):
    argv = []
    for key, value in mutations.items():
        text = value if isinstance(value, str) else json.dumps(value)
        # "--key value", as typed; a value that starts with "-" would be read as an option (argparse's rule), so it is glued.
        argv += [f"--{key}", text] if spaced and not text.startswith("-") else [f"--{key}={text}"]
    parses_or_one_line_error(argv)


@PROPERTY
@given(content=st.binary(max_size=80) | st.text(max_size=80).map(str.encode))
def test_any_bytes_as_the_yaml_file_never_escape_as_anything_but_configerror(content, tmp_path):
    path = tmp_path / "any.yaml"
    path.write_bytes(content)
    parses_or_one_line_error(["--config", str(path)])


def test_normalize_then_sum_refuses_the_options_it_does_not_use():
    assert GRPOConfig(multi_objective_aggregation="normalize_then_sum").multi_objective_aggregation == "normalize_then_sum"
    for kw in (dict(scale_rewards="batch"), dict(scale_rewards="none", corpo_threshold=0.5), dict(scale_rewards="none", baseline="ema")):
        with pytest.raises(ConfigError, match="multi_objective_aggregation: normalize_then_sum"):
            GRPOConfig(multi_objective_aggregation="normalize_then_sum", **kw)


def test_generation_kwargs_set_the_options_they_name_and_pass_the_rest_to_generate():
    """TRL's generation_kwargs win over the options they name (and are then checked as those options); generate's other keys pass
    through as they are; the rollout's own values (do_sample true, num_beams 1) are accepted and dropped."""
    cfg = GRPOConfig(temperature=0.9, generation_kwargs={"temperature": 0.5, "min_new_tokens": 3, "repetition_penalty": 1, "min_p": 0.05,
                                                         "no_repeat_ngram_size": 2, "suppress_tokens": [4], "do_sample": True, "num_beams": 1})
    assert (cfg.temperature, cfg.min_completion_length, cfg.repetition_penalty, cfg.min_p) == (0.5, 3, 1.0, 0.05)
    assert isinstance(cfg.repetition_penalty, float)  # transformers' processor takes only a float
    assert cfg.generation_kwargs == {"no_repeat_ngram_size": 2, "suppress_tokens": [4]}
    cfg.apply_presets()  # checked again from the split: the same split
    assert cfg.generation_kwargs == {"no_repeat_ngram_size": 2, "suppress_tokens": [4]} and cfg.temperature == 0.5
    assert GRPOConfig().generation_kwargs == {} and (GRPOConfig().repetition_penalty, GRPOConfig().min_p) == (1.0, None)  # TRL's
