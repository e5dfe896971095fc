"""Reward functions: the built-ins at their boundaries, the plug-in contract, abstention, CoRPO, errors."""

import asyncio
import json
import math
import time

import pytest
import torch
from support import OLD_DEFAULTS

from grpo_lm.advantages import group_advantages
from grpo_lm.cli import main
from grpo_lm.errors import ConfigError, RewardFunctionError
from grpo_lm.lm.run_log import frac_pos_adv_incorrect
from grpo_lm.lm.scoring import RewardSet
from reward_fns import REWARD_FUNCS, load_reward_func

STATE = {"step": 0, "epoch": 0.0}


def call(spec, completions, answers=None, params=None, completion_ids=None):
    _, fn = load_reward_func(spec, params)
    kwargs = {"prompts": ["p"] * len(completions), "completions": completions, "completion_ids": completion_ids, "trainer_state": STATE}
    if answers is not None:
        kwargs["answer"] = answers
    return fn(**kwargs)


@pytest.mark.parametrize(
    "spec, params, completions, answers, expected",
    [
        ("exact_match", None, ["4", " 4\n", "4.0", "", "44"], ["4"] * 5, [1.0, 1.0, 0.0, 0.0, 0.0]),
        ("exact_match", {"strip": False}, ["4", " 4"], ["4", "4"], [1.0, 0.0]),
        ("exact_match", {"lowercase": True, "collapse_whitespace": True}, ["A  b", "ab"], ["a b", "a b"], [1.0, 0.0]),
        ("numeric_match", None, ["12", "12.0", "x 12 y", "-12", "", "1,000"], ["12", "12", "12", "12", "12", "1000"],
         [1.0, 1.0, 1.0, 0.0, 0.0, 1.0]),
        ("numeric_match", {"tolerance": 0.5}, ["12.5", "12.51", "11.5"], ["12"] * 3, [1.0, 0.0, 1.0]),
        ("numeric_match", {"tolerance": 0.1, "relative": True}, ["110", "111"], ["100", "100"], [1.0, 0.0]),
        ("numeric_match", None, ["3"], ["three"], [None]),
        ("char_credit", None, ["1234", "1243", "123", "12345", "", "4321"], ["1234"] * 6, [1.0, 0.5, 0.75, 0.8, 0.0, 0.0]),
        ("char_credit", None, [""], [""], [1.0]),
        ("grading_table", None, ["50", "51", "49", "60", "61", "x"], ["50"] * 6, [1.0, 0.5, 0.5, 0.25, 0.0, 0.0]),
        ("grading_table", {"table": {"0": 1, "3": 0.3}, "default": -1}, ["5", "8", "9"], ["5"] * 3, [1.0, 0.3, -1.0]),
    ],
)
def test_correctness_and_graded_builtins(spec, params, completions, answers, expected):
    assert call(spec, completions, answers, params) == pytest.approx(expected)


@pytest.mark.parametrize(
    "spec, params, completions, ids, expected",
    [
        ("format_regex", None, ["<answer>1</answer>", "x<answer></answer>y", "<answer>1", ""], None, [1.0, 1.0, 0.0, 0.0]),
        ("format_regex", {"pattern": r"\d+", "full_match": True, "reward": 0.5}, ["12", "12a"], None, [0.5, 0.0]),
        # DAPO overlong: Lmax 8, cache 4 -> 0 up to 4 tokens, -0.25 per token after, -1 from 8 on
        ("overlong_penalty", {"max_length": 8, "cache_length": 4}, ["x"] * 5, [[0] * n for n in (4, 5, 7, 8, 9)],
         [0.0, -0.25, -0.75, -1.0, -1.0]),
        ("overlong_penalty", {"max_length": 4, "cache_length": 4}, ["abc", "abcde"], None, [-0.75, -1.0]),  # characters without ids
        ("length_penalty", {"target": 3, "scale": 1}, ["abc", "a", "abcdef"], None, [0.0, -2.0, -3.0]),
        ("repetition_penalty", {"ngram": 1}, ["abc", "aab", "aaa", ""], None, [0.0, -1 / 3, -2 / 3, 0.0]),
    ],
)
def test_shaping_builtins(spec, params, completions, ids, expected):
    assert call(spec, completions, params=params, completion_ids=ids) == pytest.approx(expected)


def test_every_builtin_has_a_doctest_example():
    for name, entry in REWARD_FUNCS.items():
        if name.startswith("test_"):
            continue
        assert ">>>" in (entry.fn.__doc__ or ""), name


def test_trl_docs_reward_runs_unchanged(tiny_model_dir, sevens_jsonl, tmp_path):
    # Written exactly as in TRL's documentation: only the arguments it needs, then **kwargs.
    plugin = tmp_path / "trl_rewards.py"
    plugin.write_text(
        "def reward_len(completions, **kwargs):\n"
        "    return [-abs(20 - len(completion)) for completion in completions]\n"
    )
    out = tmp_path / "run"
    args = ["train", "--model_name_or_path", str(tiny_model_dir), "--dataset_name", str(sevens_jsonl), "--output_dir", str(out),
            "--reward_funcs", f"{plugin}:reward_len", "--num_generations", "4", "--prompts_per_step", "2", "--max_steps", "2",
            "--num_eval_prompts", "4", "--max_completion_length", "4", "--logging_steps", "1"]
    assert main(args) == 0
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == 2 and rows[0]["rewards/reward_len/mean"] <= -16  # completions are at most 4 characters


def test_module_function_spec_and_factory_params():
    names_fn = RewardSet.from_specs(["reward_fns.partial_credit:char_credit", "numeric_match"], params={"numeric_match": {"tolerance": 1}})
    assert names_fn.names == ["char_credit", "numeric_match"]
    total, per = names_fn.score(["p", "p"], ["11", "14"], None, {"answer": ["12", "12"]}, STATE)
    assert per["numeric_match"] == [1.0, 0.0] and total.tolist() == pytest.approx([1.5, 0.5])


@pytest.mark.parametrize(
    "specs, params, message",
    [
        (["nope"], None, "unknown reward function 'nope'; known: char_credit, code_tests, exact_match"),
        (["missing_file.py:fn"], None, "no such file 'missing_file.py'"),
        (["no_such_module_xyz:fn"], None, "cannot import module 'no_such_module_xyz'"),
        (["reward_fns.partial_credit:nothing"], None, "has no 'nothing'"),
        (["reward_fns.partial_credit:__doc__"], None, "is a str, not a callable"),
        (["char_credit"], {"char_credit": {"x": 1}}, "plain reward function and takes no parameters"),
        (["numeric_match"], {"numeric_match": {"tolerence": 1}}, "unexpected keyword argument 'tolerence'"),
        (["exact_match"], {"char_credit": {}}, "not in reward_funcs"),
    ],
)
def test_bad_specs_name_the_problem(specs, params, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(")):
        RewardSet.from_specs(specs, params=params)


def test_file_plugin_whose_attribute_is_not_callable(tmp_path):
    plugin = tmp_path / "p.py"
    plugin.write_text("score = 3\n")
    with pytest.raises(ConfigError, match="is a int, not a callable"):
        RewardSet.from_specs([f"{plugin}:score"])


def test_mixed_abstention_across_functions():
    def only_even(completions, **kwargs):
        return [1.0 if i % 2 == 0 else None for i in range(len(completions))]

    def only_first_two(completions, **kwargs):
        return [0.5, 0.5] + [None] * (len(completions) - 2)

    rs = RewardSet(["even", "first_two"], [only_even, only_first_two], [1.0, 2.0])
    total, per = rs.score(["p"] * 4, ["a", "b", "c", "d"], None, {"answer": ["x"] * 4}, STATE)
    # sample 0: 1 + 2*0.5; sample 1: only first_two; sample 2: only even; sample 3: everyone abstains
    assert total[:3].tolist() == pytest.approx([2.0, 1.0, 1.0]) and math.isnan(total[3])
    assert per["even"] == [1.0, None, 1.0, None]


def test_all_abstaining_sample_gets_zero_advantage(tiny_model_dir, sevens_jsonl, tmp_path):
    from grpo_lm.config import GRPOConfig
    from grpo_lm.lm.trainer import GRPOTrainer
    from reward_fns.registry import register

    if "test_abstain_odd" not in REWARD_FUNCS:
        @register("test_abstain_odd")
        def abstain_odd(completions, **kwargs):
            """Scores even samples by length, abstains on odd ones."""
            return [float(len(c)) if i % 2 == 0 else None for i, c in enumerate(completions)]

    cfg = GRPOConfig(**{**OLD_DEFAULTS, **dict(model_name_or_path=str(tiny_model_dir), dataset_name=str(sevens_jsonl), output_dir=str(tmp_path / "r"),
                     reward_funcs=["test_abstain_odd"], num_generations=4, prompts_per_step=2, max_steps=1, num_eval_prompts=4)})
    trainer = GRPOTrainer(args=cfg, log=lambda *_: None)
    rollout, batch = trainer.generate_and_score()
    assert (batch["advantages"][1::2] == 0).all()
    # As TRL's nanmean / nanstd: each group's statistics are its two scored members', not four with two zeros.
    for k in range(2):
        scored = batch["rewards"][4 * k:4 * k + 4:2]  # the lengths of completions 0 and 2 of group k
        centred = scored - scored.mean()
        expect = torch.zeros(2) if scored[0] == scored[1] else centred / (scored.std(unbiased=cfg.unbiased_std) + 1e-4)
        assert torch.allclose(batch["advantages"][4 * k:4 * k + 4:2], expect)
    row = trainer.run_log.step_metrics(batch, {}, step=1, completions_sampled=8, num_tokens=0, epoch=0.0, step_time=0.0, peak_mb=0.0)
    assert row["reward"] == pytest.approx(float(batch["rewards"][::2].mean()))
    assert row["reward_std"] == pytest.approx(float(batch["rewards"][::2].std()))  # Bessel-corrected, over the batch, as TRL logs it
    logged = trainer.run_log.completion_rows(batch, rollout, 4, step=1)
    assert [r["reward"] is None for r in logged] == [False, True, False, True] and logged[1]["advantage"] == 0.0


def test_async_reward_functions_are_awaited_concurrently():
    async def slow_a(completions, **kwargs):
        await asyncio.sleep(0.3)
        return [1.0] * len(completions)

    async def slow_b(completions, **kwargs):
        await asyncio.sleep(0.3)
        return [2.0] * len(completions)

    rs = RewardSet(["a", "b"], [slow_a, slow_b], [1.0, 1.0])
    start = time.perf_counter()
    total, _ = rs.score(["p"], ["c"], None, {}, STATE)
    assert total.tolist() == [3.0]
    assert time.perf_counter() - start < 0.55  # two 0.3 s sleeps overlapped


@pytest.mark.parametrize(
    "returned, message",
    [
        (lambda n: [1.0] * (n - 1), "returned 2 values for 3 completions"),
        (lambda n: 1.0, "returned a float for 3 completions"),
        (lambda n: [1.0, float("nan"), 1.0], r"returned nan for sample 1 \(prompt 'p1'\)"),
        (lambda n: [1.0, 1.0, float("inf")], "returned inf for sample 2"),
        (lambda n: [1.0, "high", 1.0], "returned 'high' for sample 1"),
    ],
)
def test_bad_return_values_name_function_and_sample(returned, message):
    def bad(completions, **kwargs):
        return returned(len(completions))

    with pytest.raises(RewardFunctionError, match=f"reward function 'bad' {message}"):
        RewardSet(["bad"], [bad], [1.0]).score(["p0", "p1", "p2"], ["a", "b", "c"], None, {}, STATE)


def test_raising_function_is_named_with_the_offending_sample():
    def picky(completions, **kwargs):
        return [1.0 / (len(c) - 2) for c in completions]  # ZeroDivisionError on a 2-character completion

    with pytest.raises(RewardFunctionError, match=r"'picky' raised ZeroDivisionError: .* on sample 2 \(prompt 'p2', completion 'ab'\)"):
        RewardSet(["picky"], [picky], [1.0]).score(["p0", "p1", "p2"], ["abc", "abcd", "ab"], None, {}, STATE)


def test_failing_reward_stops_the_run_with_one_line_and_keeps_the_checkpoint(tiny_model_dir, sevens_jsonl, tmp_path, capsys):
    plugin = tmp_path / "flaky.py"
    plugin.write_text(
        "def flaky(completions, trainer_state, **kwargs):\n"
        "    if trainer_state.global_step >= 2:\n"
        "        raise RuntimeError('scorer went away')\n"
        "    return [0.0] * len(completions)\n"
    )
    out = tmp_path / "run"
    args = ["train", "--model_name_or_path", str(tiny_model_dir), "--dataset_name", str(sevens_jsonl), "--output_dir", str(out),
            "--reward_funcs", f"{plugin}:flaky", "--num_generations", "2", "--prompts_per_step", "2", "--max_steps", "5",
            "--save_steps", "2", "--num_eval_prompts", "2", "--max_completion_length", "3", "--logging_steps", "1"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    # the one line, then the plug-in's frame (tests/test_reward_limits.py checks those lines)
    assert err[-3].startswith("grpo-lm train: error: reward function 'flaky' raised RuntimeError: scorer went away on sample 0")
    assert (out / "checkpoint-2" / "trainer_state.pt").is_file()
    # ... and the run resumes from it once the scorer is fixed
    plugin.write_text("def flaky(completions, **kwargs):\n    return [0.0] * len(completions)\n")
    assert main([*args, "--resume"]) == 0
    assert len((out / "metrics.jsonl").read_text().splitlines()) == 5


def test_corpo_gives_the_four_wrong_answers_no_positive_advantage():
    wrong = torch.tensor([-1.0, -0.8, -0.9, -0.7])
    grpo = group_advantages(wrong, 4, scale="none")
    assert grpo[3].item() == pytest.approx(0.15)  # plain GRPO reinforces the -0.7 wrong answer
    corpo = group_advantages(wrong, 4, scale="none", corpo_threshold=0.0)
    assert (corpo < 0).all() and corpo.tolist() == pytest.approx([-1.0, -0.8, -0.9, -0.7])
    # once the group mean passes the threshold, CoRPO is ordinary centring
    good = torch.tensor([1.0, 0.5, 1.0, 0.5])
    assert group_advantages(good, 4, scale="none", corpo_threshold=0.2).tolist() == pytest.approx(group_advantages(good, 4, scale="none").tolist())
    # a uniformly correct group still gets exactly 0; a uniformly failed one is pushed down
    assert group_advantages(torch.ones(4), 4, scale="none", corpo_threshold=0.5).tolist() == [0.0] * 4
    assert group_advantages(torch.zeros(4), 4, scale="none", corpo_threshold=0.5).tolist() == [-0.5] * 4
    with pytest.raises(ValueError, match="scale='none'"):
        group_advantages(wrong, 4, corpo_threshold=0.0)


def test_corpo_needs_unscaled_advantages_in_the_config():
    from grpo_lm.config import GRPOConfig

    with pytest.raises(ConfigError, match="corpo_threshold: .* also set scale_rewards: none"):
        GRPOConfig(corpo_threshold=0.5)
    GRPOConfig(corpo_threshold=0.5, scale_rewards="none")


def test_frac_pos_adv_incorrect():
    adv = torch.tensor([0.5, 0.2, -0.1, -0.6])
    correct = torch.tensor([1.0, 0.0, 0.0, 0.0])
    assert frac_pos_adv_incorrect(adv, correct) == pytest.approx(1 / 3)
    assert frac_pos_adv_incorrect(adv, torch.ones(4)) is None


BUILTINS = sorted(name for name in REWARD_FUNCS if not name.startswith("test_"))
TEXTS = ["<answer>42</answer>", "42", "x = 41.5", "", "abab abab abab", "forty-two 42 42"]


@pytest.mark.parametrize("with_ids", [False, True])
@pytest.mark.parametrize("name", BUILTINS)
def test_builtins_score_conversational_completions_like_plain_text(name, with_ids):
    entry = REWARD_FUNCS[name]
    fn = entry.fn() if entry.factory else entry.fn
    n = len(TEXTS)
    common = {"completion_ids": [[0] * (2 * i) for i in range(n)] if with_ids else None, "trainer_state": STATE, "answer": ["42"] * n}
    plain = fn(prompts=["6 x 7 ="] * n, completions=TEXTS, **common)
    chat = fn(prompts=[[{"role": "user", "content": "6 x 7 ="}]] * n, completions=[[{"role": "assistant", "content": t}] for t in TEXTS],
              **common)
    assert len(plain) == n and chat == plain


def test_completion_text_reads_both_formats_and_names_what_it_expected():
    from reward_fns import completion_text

    assert completion_text("a") == "a"
    assert completion_text([{"role": "user", "content": "q"}, {"role": "assistant", "content": "a"}]) == "a"
    for bad in (None, [], ["a"], {"role": "assistant", "content": "a"}, [{"role": "assistant", "content": None}]):
        with pytest.raises(TypeError, match=r'expected a str or a non-empty list of \{"role": \.\.\., "content": str\} messages'):
            completion_text(bad)


def test_normalize_then_sum_standardises_each_function_in_the_trainer(tiny_model_dir, sevens_jsonl, tmp_path):
    from grpo_lm.advantages import normalize_then_sum_advantages
    from grpo_lm.config import GRPOConfig
    from grpo_lm.lm.trainer import GRPOTrainer

    def length(completions, **kwargs):  # varied by position, so every group has a signal whatever the untrained model writes
        return [float(len(c) + i % 4) for i, c in enumerate(completions)]

    def sevens(completions, **kwargs):  # on a scale 100 times larger, abstaining on every third completion
        return [100.0 * (c.count("7") + i % 2) if i % 3 else None for i, c in enumerate(completions)]

    cfg = GRPOConfig(output_dir=str(tmp_path / "r"), num_generations=4, per_device_train_batch_size=8, max_steps=1, max_completion_length=8,
                     multi_objective_aggregation="normalize_then_sum", reward_weights=[1.0, 0.5])
    from datasets import Dataset

    rows = [json.loads(line) for line in sevens_jsonl.read_text().splitlines()]
    trainer = GRPOTrainer(model=str(tiny_model_dir), reward_funcs=[length, sevens], args=cfg, train_dataset=Dataset.from_list(rows),
                          log=lambda *_: None)
    _, batch = trainer.generate_and_score()
    per_func = torch.tensor([[math.nan if v is None else v for v in batch["per_func"][n]] for n in ("length", "sevens")]).T
    expect = normalize_then_sum_advantages(per_func, torch.tensor([1.0, 0.5]), 4, unbiased_std=True)
    assert torch.equal(batch["advantages"], expect) and batch["advantages"].abs().sum() > 0
