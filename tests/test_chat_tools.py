"""Conversational prompts with an environment (grpo_lm.lm.environments, grpo_lm.lm.chat): the chat template renders the tools,
a ``<tool_call>`` JSON turn calls them, and each observation appends exactly the template's tokens for the new messages; the
model's tokens alone are trained; TRL's ``tools=`` and ``environment_factory=``; the one-line refusals."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import torch
from datasets import Dataset
from support import OLD_DEFAULTS

from grpo_lm.config import GRPOConfig
from grpo_lm.errors import ConfigError
from grpo_lm.lm import episodes, generation
from grpo_lm.lm.chat import render_conversation
from grpo_lm.lm.environments import ToolEnvironment, add, describe_tool, parse_tool_calls
from grpo_lm.lm.episodes import ChatEpisodes, run_episodes
from grpo_lm.lm.models import load_model_and_tokenizer
from grpo_lm.lm.trainer import GRPOTrainer
from grpo_lm.outputs import read_jsonl

GRPO_LM = Path(sys.executable).with_name("grpo-lm")
ENV_FILE = '''
from grpo_lm.lm.environments import ToolEnvironment, add


class Env(ToolEnvironment):
    """Sums with an add tool; a turn that is neither a tool call nor a number is asked again (a user message)."""

    tools = (add,)

    def step(self, text):
        obs, reward, done = super().step(text)
        if done and not text.strip().isdigit():
            return "Call add, or answer with a number.", 0.0, False
        return obs, reward, done
'''
CALL = '<tool_call>\n{"name": "add", "arguments": {"a": 2, "b": 3}}\n</tool_call>'
RESULT = "<|im_start|>user\n<tool_response>\n5\n</tool_response><|im_end|>\n<|im_start|>assistant\n"
"""What the template writes after the model's EOS for add's result, and the next generation prompt (after a newline)."""


def launch(*args: object) -> subprocess.CompletedProcess:
    """``grpo-lm ARGS`` as a user runs it (as tests/test_environments.py launches it), on one thread."""
    return subprocess.run([str(GRPO_LM), *map(str, args)], capture_output=True, text=True, timeout=600,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})


def chat_rows(n: int) -> list[dict[str, Any]]:
    return [{"prompt": [{"role": "user", "content": f"What is {a}+{a + 1}?"}], "answer": str(2 * a + 1)} for a in range(n)]


@pytest.fixture(scope="module")
def env_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("chat_env") / "env.py"
    path.write_text(ENV_FILE)
    return path


@pytest.fixture(scope="module")
def chat_jsonl(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("chat_data") / "data.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in chat_rows(24)))
    return path


def script(monkeypatch: pytest.MonkeyPatch, turns: list[str]) -> None:
    """Sampling replaced by a script: a model turn is ``turns[k]`` + EOS, k its index in the episode (the assistant
    headers in its context, less one), the last one repeated; the rest of the episode machinery is real."""
    def sample(model: Any, tokenizer: Any, enc: dict[str, torch.Tensor], **kwargs: Any) -> generation.Rollout:
        rows = []
        for context in enc["input_ids"]:
            k = tokenizer.decode(context).count("<|im_start|>assistant") - 1
            rows.append(tokenizer(turns[min(k, len(turns) - 1)], add_special_tokens=False)["input_ids"] + [tokenizer.eos_token_id])
        width = max(map(len, rows))
        ids = torch.tensor([r + [tokenizer.pad_token_id] * (width - len(r)) for r in rows])
        return generation._rollout(tokenizer, enc, ids, generation.eos_token_ids(model, tokenizer))

    monkeypatch.setattr(episodes, "sample_encoded", sample)


def runs_of_ones(mask: torch.Tensor) -> list[tuple[int, int]]:
    """The [start, end) spans where ``mask`` is true."""
    spans, start = [], None
    for k, on in enumerate([*mask.tolist(), False]):
        if on and start is None:
            start = k
        elif not on and start is not None:
            spans.append((start, k))
            start = None
    return spans


class Adder(ToolEnvironment):
    tools = (add,)


def test_a_tool_call_turn_runs_the_tool_and_appends_the_templates_tool_message(tiny_tool_chat_model_dir, monkeypatch):
    model, tok = load_model_and_tokenizer(str(tiny_tool_chat_model_dir))
    script(monkeypatch, [CALL, "5"])
    schemas = [describe_tool(add)]
    chat = ChatEpisodes(str(tiny_tool_chat_model_dir), schemas, "hermes")
    rows = chat_rows(2)
    rows[0] = {"prompt": [{"role": "user", "content": "What is 2+3?"}], "answer": "5"}
    episodes = run_episodes(model, tok, rows, Adder, "adder", max_turns=3, max_completion_length=40, max_transcript_length=200, chat=chat)
    first = render_conversation(tok, rows[0]["prompt"], schemas, None, add_generation_prompt=True)
    assert tok.decode(episodes.rollout.prompt_ids[0][episodes.rollout.prompt_mask[0].bool()]) == first
    assert '"name": "add"' in first  # the schema is in the prompt
    # The transcript: the model's call as sampled (its EOS included), the template's tool message, then the answer.
    ids, trained = episodes.rollout.completion_ids[0], episodes.rollout.completion_mask[0]
    real = episodes.rollout.attention_mask[0].bool()
    assert tok.decode(ids[real]) == CALL + "<|im_end|>" + "\n" + RESULT + "5<|im_end|>"
    eos = [tok.eos_token_id]
    model_ids = tok(CALL, add_special_tokens=False)["input_ids"] + eos + tok("5", add_special_tokens=False)["input_ids"] + eos
    assert ids[trained.bool()].tolist() == model_ids  # the model's tokens, exactly, are the trained ones
    assert tok.decode(ids[real & ~trained.bool()]) == "\n" + RESULT  # and the template's are masked out
    assert episodes.turns[0] == [
        {"role": "model", "text": CALL, "tool_calls": [{"name": "add", "arguments": {"a": 2, "b": 3}}]},
        {"role": "environment", "text": "\n" + RESULT, "tool": True},
        {"role": "model", "text": "5"},
    ]
    assert episodes.rewards == [1.0, 0.0] and episodes.tool_calls == [1, 1] and episodes.tool_errors == [0, 0]
    assert episodes.messages is not None and episodes.messages[0] == [
        {"role": "assistant", "content": "", "tool_calls": [{"type": "function", "function": {"name": "add", "arguments": {"a": 2, "b": 3}}}]},
        {"role": "tool", "name": "add", "content": "5"},
        {"role": "assistant", "content": "5"},
    ]


def slow(seconds: float) -> str:
    """Sleep.

    Args:
        seconds: how long
    """
    time.sleep(seconds)
    return "woke"


def test_bad_json_unknown_tools_timeouts_and_several_calls_become_tool_messages():
    class Tools(ToolEnvironment):
        tools = (add, slow)
        tool_timeout = 0.2
        tool_format = "hermes"

    env = Tools()
    env.reset({"answer": "5"})
    assert env.step('<tool_call>{"name": "add", "arguments": {"a": 2</tool_call>') == (
        [{"role": "tool", "name": "", "content": "error: bad tool call '{\"name\": \"add\", \"arguments\": {\"a\": 2': not a JSON object "
                                                "with a name and arguments"}], None, False)
    assert env.step('<tool_call>{"name": "mul", "arguments": {}}</tool_call>')[0] == [
        {"role": "tool", "name": "mul", "content": "error: no tool 'mul'; tools: add, slow"}]
    assert env.step('<tool_call>{"name": "add", "arguments": {"a": 2}}</tool_call>')[0][0]["content"].startswith("error: TypeError")
    start = time.monotonic()
    two = env.step('<tool_call>{"name": "slow", "arguments": {"seconds": 5}}</tool_call>\n' + CALL)
    assert two[0] == [{"role": "tool", "name": "slow", "content": "error: timeout after 0.2 s"}, {"role": "tool", "name": "add", "content": "5"}]
    assert time.monotonic() - start < 2
    assert env.step("<tool_call>\n{\"name\": \"add\", \"argu")[0][0]["content"].startswith("error: bad tool call")  # cut off: an error
    assert env.step("5") == (None, 1.0, True)
    assert (env.tool_calls, env.tool_errors) == (6, 5)
    # The <tool> syntax is not a chat call, and a chat call is not a text run's call.
    assert parse_tool_calls("<tool>add(1,2)</tool>", "hermes") is None and parse_tool_calls(CALL, "python") is None


def test_a_conversational_episode_batch_trains_the_models_tokens_only(tiny_tool_chat_model_dir, chat_jsonl, env_file, tmp_path):
    """The trainer's batch from the sampling model: each observation is the template's user turn after the model's EOS, its
    tokens attended and untrained; the model's tokens decode to its turns."""
    cfg = GRPOConfig(**{**OLD_DEFAULTS, **dict(
            model_name_or_path=str(tiny_tool_chat_model_dir), dataset_name=str(chat_jsonl), environment=f"{env_file}:Env",
                     output_dir=str(tmp_path / "run"), num_generations=4, prompts_per_step=2, max_completion_length=6, max_turns=3,
                     max_transcript_length=80, max_prompt_length=400, num_eval_prompts=4, max_steps=1)})
    trainer = GRPOTrainer(args=cfg, log=lambda *a, **k: None)
    rollout, batch = trainer.generate_and_score()
    tok = trainer.tokenizer
    asked = "\n<|im_start|>user\nCall add, or answer with a number.<|im_end|>\n<|im_start|>assistant\n"
    assert '"name": "add"' in tok.decode(rollout.prompt_ids[0])
    for i, turns in enumerate(batch["turns"]):
        ids, trained, seen = rollout.completion_ids[i], rollout.completion_mask[i].bool(), rollout.attention_mask[i].bool()
        env_turns = [t["text"] for t in turns if t["role"] == "environment"]
        assert tok.decode(ids[seen & ~trained]) == "".join(env_turns)
        assert all(t == asked for t in env_turns if "<tool_response>" not in t)
        assert tok.decode(ids[trained], skip_special_tokens=True) == "".join(t["text"] for t in turns if t["role"] == "model")
        # One run of trained tokens per model turn, each ending with its EOS, but for a last turn cut off at max_completion_length.
        runs = [ids[a:b].tolist() for a, b in runs_of_ones(trained)]
        assert len(runs) == sum(t["role"] == "model" for t in turns)
        assert all(r[-1] == tok.eos_token_id for r in runs[:-1]) and (runs[-1][-1] == tok.eos_token_id or len(runs[-1]) == 6)
    assert any(t["role"] == "environment" for turns in batch["turns"] for t in turns)  # some episode went past one turn


def test_the_console_script_trains_a_chat_environment_and_logs_marked_transcripts(tiny_tool_chat_model_dir, chat_jsonl, env_file, tmp_path):
    out = tmp_path / "run"
    done = launch("train", "--model_name_or_path", tiny_tool_chat_model_dir, "--dataset_name", chat_jsonl, "--environment", f"{env_file}:Env",
                  "--output_dir", out, "--max_steps", 2, "--num_generations", 2, "--prompts_per_step", 2, "--max_completion_length", 6,
                  "--max_turns", 3, "--max_transcript_length", 80, "--max_prompt_length", 400, "--num_eval_prompts", 2, "--eval_strategy", "no",
                  "--logging_steps", 1)
    assert done.returncode == 0 and "Traceback" not in done.stderr, done.stdout + done.stderr[-3000:]
    # The fixture's EOS bias is a generation_config.sequence_bias: sampling steps aside from fast_decoder for it by itself, scoring not.
    assert "forward: grpo_lm fast_decoder" in done.stdout + done.stderr
    assert "sampling: the model's generate (generation_config.sequence_bias" in done.stdout + done.stderr
    assert [r["step"] for r in read_jsonl(out / "metrics.jsonl")] == [1, 2]
    logged = read_jsonl(out / "completions.jsonl")
    assert logged and all(r["completion"] == "".join(t["text"] for t in r["turns"]) for r in logged)
    assert all(isinstance(r["prompt"], list) and r["prompt"][0]["role"] == "user" for r in logged)
    assert any("<|im_start|>user\nCall add" in t["text"] for r in logged for t in r["turns"] if t["role"] == "environment")


def test_a_template_without_tools_is_refused_in_one_line(tiny_chat_model_dir, chat_jsonl, env_file, tmp_path):
    done = launch("train", "--model_name_or_path", tiny_chat_model_dir, "--dataset_name", chat_jsonl, "--environment", f"{env_file}:Env",
                  "--output_dir", tmp_path / "run", "--max_steps", 1)
    lines = [line for line in done.stderr.splitlines() if line.strip() and "it/s" not in line]
    assert done.returncode == 2 and "Traceback" not in done.stderr and len(lines) == 1, done.stderr
    assert f"the chat template of '{tiny_chat_model_dir}' renders no tools" in lines[0] and "tokenizer.chat_template" in lines[0]
    assert not (tmp_path / "run").exists()


# ------------------------------------------------------------------ TRL's tools= and environment_factory= ----
def api_config(out: Path, **extra: Any) -> GRPOConfig:
    return GRPOConfig(output_dir=str(out), num_generations=2, prompts_per_step=2, max_completion_length=40, max_turns=3,
                      max_transcript_length=200, max_prompt_length=400, num_eval_prompts=2, max_steps=1, **extra)


def test_tools_argument_calls_the_functions_and_the_reward_functions_score_the_answer(tiny_tool_chat_model_dir, monkeypatch, tmp_path):
    calls: list[tuple[int, int]] = []

    def mul(a: int, b: int) -> int:
        """Multiply two integers.

        Args:
            a: the first factor
            b: the second factor
        """
        calls.append((a, b))
        return a * b

    seen: list[Any] = []

    def is_six(completions: list[Any], **kwargs: Any) -> list[float]:
        seen.extend(completions)
        return [float(c[-1]["content"] == "6") for c in completions]

    script(monkeypatch, ['<tool_call>\n{"name": "mul", "arguments": {"a": 2, "b": 3}}\n</tool_call>', "6"])
    trainer = GRPOTrainer(model=str(tiny_tool_chat_model_dir), reward_funcs=is_six, args=api_config(tmp_path / "run", tool_timeout=0.5),
                          train_dataset=Dataset.from_list(chat_rows(8)), tools=[mul], log=lambda *a, **k: None)
    assert trainer.env().tool_timeout == 0.5  # the config's limit
    rollout, batch = trainer.generate_and_score()
    assert calls and set(calls) == {(2, 3)}
    assert batch["per_func"]["environment"] == [None] * 4 and batch["rewards"].tolist() == [1.0] * 4  # the reward function's alone
    assert seen[0][1] == {"role": "tool", "name": "mul", "content": "6"}  # TRL's completions: the messages after the prompt
    with pytest.raises(ConfigError, match=r"^tools: the final answer is scored by the reward functions, and none is given"):
        GRPOTrainer(model=str(tiny_tool_chat_model_dir), args=api_config(tmp_path / "none"), train_dataset=Dataset.from_list(chat_rows(8)),
                    tools=[mul], log=lambda *a, **k: None)


class Counter:
    """TRL's environment_factory shape: public methods are tools, reset(**row) gives text, get_reward() scores."""

    def __init__(self) -> None:
        self.total = 0
        self.target = 0

    def reset(self, **row: Any) -> str:
        self.target = int(row["answer"])
        return " Count up to it."

    def increment(self, step: int) -> int:
        """Add to the counter.

        Args:
            step: how much to add
        """
        self.total += step
        return self.total

    def get_reward(self) -> float:
        return float(self.total == self.target)


def test_environment_factory_objects_are_the_tools_the_reward_and_what_rewards_read(tiny_tool_chat_model_dir, monkeypatch, tmp_path):
    read: list[Any] = []

    def total_seen(environments: list[Any], **kwargs: Any) -> list[float]:
        read.extend(environments)
        return [0.5 * e.total for e in environments]

    script(monkeypatch, ['<tool_call>\n{"name": "increment", "arguments": {"step": 3}}\n</tool_call>', "done"])
    rows = [{"prompt": [{"role": "user", "content": "Target?"}], "answer": str(a)} for a in (3, 4, 3, 4)]
    trainer = GRPOTrainer(model=str(tiny_tool_chat_model_dir), reward_funcs=total_seen,
                          args=api_config(tmp_path / "run", eval_fraction=0.5, tool_timeout=0.5), train_dataset=Dataset.from_list(rows),
                          environment_factory=Counter, log=lambda *a, **k: None)
    assert trainer.env().tool_timeout == 0.5  # the config's limit
    rollout, batch = trainer.generate_and_score()
    assert "Target? Count up to it." in trainer.tokenizer.decode(rollout.prompt_ids[0])  # reset's text on the last message
    targets = [int(a) for a in batch["columns"]["answer"]]
    assert batch["per_func"]["environment"] == [float(t == 3) for t in targets]  # get_reward, once per episode
    assert all(isinstance(e, Counter) and e.total == 3 for e in read) and batch["per_func"]["total_seen"] == [1.5] * 4
    assert batch["rewards"].tolist() == [float(t == 3) + 1.5 for t in targets]


def test_what_does_not_map_is_refused_in_one_line(tiny_tool_chat_model_dir, tmp_path):
    data = Dataset.from_list(chat_rows(8))

    class NoReward(Counter):
        get_reward = None  # type: ignore[assignment]

    with pytest.raises(ConfigError, match=r"^environment_factory: a dict of factories .* is not implemented"):
        GRPOTrainer(model=str(tiny_tool_chat_model_dir), args=api_config(tmp_path / "a"), train_dataset=data,
                    environment_factory={"count": Counter}, log=lambda *a, **k: None)
    with pytest.raises(ConfigError, match=r"^environment_factory: its NoReward has no get_reward method and no reward_funcs"):
        GRPOTrainer(model=str(tiny_tool_chat_model_dir), args=api_config(tmp_path / "b"), train_dataset=data,
                    environment_factory=NoReward, log=lambda *a, **k: None)
    with pytest.raises(ConfigError, match=r"^environment: 'guess_number' is set, and tools= or environment_factory= is given too"):
        GRPOTrainer(model=str(tiny_tool_chat_model_dir), args=api_config(tmp_path / "c", environment="guess_number"), train_dataset=data,
                    environment_factory=Counter, log=lambda *a, **k: None)
    assert GRPOConfig(max_tool_calling_iterations=3).max_turns == 4  # TRL's tool-call limit maps: three calls, then the answer
