"""Multi-turn environments and tool calls in LM mode (grpo_lm.lm.environments): the loss mask over environment tokens,
episode groups through the shared advantage core, tool errors and timeouts, max_turns, a plug-in environment from a file,
one-line refusals, a run resumed mid-way after an environment failure matching the straight run step for step, and two
processes under torchrun making the update of one."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from support import OLD_DEFAULTS, free_port, old_default_flags

from grpo_lm.advantages import group_advantages
from grpo_lm.checkpoints import list_checkpoints
from grpo_lm.config import GRPOConfig
from grpo_lm.errors import ConfigError
from grpo_lm.lm.environments import ToolEnvironment, call_tool, describe_tool, load_environment
from grpo_lm.lm.episodes import run_episodes
from grpo_lm.lm.generation import position_ids_from_mask
from grpo_lm.lm.logprobs import token_logprobs
from grpo_lm.lm.models import load_model_and_tokenizer
from grpo_lm.lm.trainer import GRPOTrainer
from grpo_lm.losses import policy_loss
from grpo_lm.outputs import read_jsonl

GRPO_LM = Path(sys.executable).with_name("grpo-lm")
ECHO_ENV = '''
import os

RESETS = [0]


class Echo:
    """Answers every turn with 'ok;'; the episode ends on a turn with a 7 in it. Reward: -|len - 2| / 4 per turn."""

    def reset(self, row):
        RESETS[0] += 1
        if RESETS[0] > int(os.environ.get("ECHO_FAIL_AFTER_RESETS", "1000000")):
            raise RuntimeError("the echo server went away")
        return ""

    def step(self, text):
        return "ok;", -abs(len(text) - 2) / 4, "7" in text
'''
NOT_DESCRIBED = '''
from grpo_lm.lm.environments import ToolEnvironment


def mystery(x):
    return x


class Tools(ToolEnvironment):
    tools = (mystery,)
'''
MEASURED = {"step_time", "memory/peak_mb", "wall_seconds"}


def launch(*args: object, **env: str) -> subprocess.CompletedProcess:
    """``grpo-lm ARGS`` as a user runs it, on one thread (so that runs compute the same floats)."""
    return subprocess.run([str(GRPO_LM), *map(str, args)], capture_output=True, text=True, timeout=600,
                          env={**os.environ, "OMP_NUM_THREADS": "1", **env})


def ok(done: subprocess.CompletedProcess) -> None:
    assert done.returncode == 0 and "Traceback" not in done.stderr, done.stdout + done.stderr[-3000:]


def one_line_error(done: subprocess.CompletedProcess) -> str:
    """The single stderr line of a run refused with exit status 2 (no traceback)."""
    lines = [line for line in done.stderr.splitlines() if line.strip() and "it/s" not in line and "step/s" not in line]
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr[-3000:]
    assert len(lines) == 1, done.stderr
    return lines[0]


@pytest.fixture(scope="module")
def echo_env(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("env") / "echo_env.py"
    path.write_text(ECHO_ENV)
    return path


def train_args(model: Path, data: Path, env: Path, out: Path, max_steps: int, *extra: object) -> list[object]:
    return ["train", *old_default_flags(), "--model_name_or_path", model, "--dataset_name", data, "--environment", f"{env}:Echo",
            "--output_dir", out, "--num_generations", 4, "--prompts_per_step", 2, "--max_completion_length", 4, "--max_turns", 3,
            "--max_transcript_length", 24, "--num_eval_prompts", 4, "--eval_strategy", "no", "--learning_rate", 3e-3,
            "--max_steps", max_steps, *extra]


# ------------------------------------------------------------------------------------ the mask ----
def test_environment_tokens_carry_no_loss_kl_or_gradient(tiny_model_dir):
    """Hand-made transcript m m e e m EOS: the environment's two tokens are attended to, and get no loss, KL or gradient."""
    model, tok = load_model_and_tokenizer(str(tiny_model_dir))
    ids = [tok.convert_tokens_to_ids(c) for c in "12ok3"] + [tok.eos_token_id]
    completion = torch.tensor([ids, ids])
    trained = torch.tensor([[1, 1, 0, 0, 1, 1]] * 2)
    attended = torch.ones_like(trained)
    prompt = torch.tensor([[tok.convert_tokens_to_ids(c) for c in "q0:"]] * 2)
    logp, entropy = token_logprobs(model, prompt, torch.ones_like(prompt), completion, attended, with_entropy=True)
    leaf = logp.detach().requires_grad_(True)
    ref = leaf.detach() - 0.5
    out = policy_loss(leaf, leaf.detach(), torch.tensor([1.0, -1.0]), trained, loss_type="grpo", epsilon=0.2, epsilon_high=0.2, beta=0.1,
                      importance_sampling_level="token", group_size=2, ref_logp=ref, max_completion_length=6, num_sequences=2, num_tokens=8)
    out.loss.backward()
    assert leaf.grad is not None and (leaf.grad[:, 2:4] == 0).all() and (leaf.grad[:, [0, 1, 4, 5]] != 0).all()
    wild = ref.clone()
    wild[:, 2:4] = -30.0  # another reference log-prob on the environment's tokens
    again = policy_loss(leaf.detach(), leaf.detach(), torch.tensor([1.0, -1.0]), trained, loss_type="grpo", epsilon=0.2, epsilon_high=0.2,
                        beta=0.1, importance_sampling_level="token", group_size=2, ref_logp=wild, max_completion_length=6, num_sequences=2,
                        num_tokens=8)
    assert float(again.loss) == pytest.approx(float(out.loss.detach())) and again.kl == pytest.approx(out.kl)
    # The environment's tokens are context: scoring with them masked out of the attention changes the model's last two log-probs.
    blind, _ = token_logprobs(model, prompt, torch.ones_like(prompt), completion, trained)
    assert not torch.allclose(blind[:, 4:], logp[:, 4:])
    assert entropy is not None


def test_an_episode_batch_masks_observations_and_groups_through_the_shared_core(tiny_model_dir, sevens_jsonl, echo_env, tmp_path):
    """The trainer's step: model tokens trained, 'ok;' observations attended only; advantages are group_advantages of the
    episode rewards; the entropy metric is the mean over the model's tokens alone."""
    cfg = GRPOConfig(**{**OLD_DEFAULTS, **dict(model_name_or_path=str(tiny_model_dir), dataset_name=str(sevens_jsonl), environment=f"{echo_env}:Echo",
                     output_dir=str(tmp_path / "run"), num_generations=4, prompts_per_step=2, max_completion_length=4, max_turns=3,
                     max_transcript_length=24, num_eval_prompts=4, max_steps=1)})
    trainer = GRPOTrainer(args=cfg, log=lambda *a, **k: None)
    rollout, batch = trainer.generate_and_score()
    tok = trainer.tokenizer
    for i, turns in enumerate(batch["turns"]):
        ids, trained, seen = rollout.completion_ids[i], rollout.completion_mask[i].bool(), rollout.attention_mask[i].bool()
        env_text = tok.decode(ids[seen & ~trained])
        assert env_text == "".join(t["text"] for t in turns if t["role"] == "environment")
        assert tok.decode(ids[trained], skip_special_tokens=True) == "".join(t["text"] for t in turns if t["role"] == "model")
        assert sum(t["role"] == "model" for t in turns) <= 3
    assert any(t["role"] == "environment" for turns in batch["turns"] for t in turns)  # some episode went past one turn
    env_rewards = torch.tensor(batch["per_func"]["environment"])
    assert torch.equal(batch["rewards"], env_rewards)
    assert batch["prompts"][:4] == [batch["prompts"][0]] * 4  # a group: G episodes of one row
    assert torch.allclose(batch["advantages"], group_advantages(env_rewards, 4, scale="group"))
    losses = trainer.optimize(rollout, batch["advantages"], batch["shards"])
    with torch.no_grad():
        _, entropy = trainer.updater.logprobs(trainer.model, rollout, slice(0, 8), with_entropy=True)
    m = rollout.completion_mask.float()
    assert losses["entropy"] == pytest.approx(float((entropy * m).sum() / m.sum()), rel=1e-4)


# ------------------------------------------------------------------------------------- tools ----
def slow(seconds: float) -> str:
    """Sleep.

    Args:
        seconds: how long
    """
    time.sleep(seconds)
    return "woke"


def divide(a: int, b: int) -> float:
    """Divide.

    Args:
        a: numerator
        b: denominator
    """
    return a / b


def test_tool_errors_and_timeouts_become_the_observation():
    tools = {"divide": divide, "slow": slow}
    assert call_tool(tools, "divide", "6, 3", 1.0).text == "2.0"
    assert call_tool(tools, "divide", "1, 0", 1.0).text == "error: ZeroDivisionError: division by zero"
    assert call_tool(tools, "divide", "1", 1.0).text.startswith("error: TypeError")
    assert call_tool(tools, "nope", "1", 1.0).text == "error: no tool 'nope'; tools: divide, slow"
    assert call_tool(tools, "divide", "os.system('x')", 1.0).text == "error: bad arguments 'os.system('x')'"
    start = time.monotonic()
    late = call_tool(tools, "slow", "5", 0.2)
    assert late.error and late.text == "error: timeout after 0.2 s" and time.monotonic() - start < 2

    class Calc(ToolEnvironment):
        tools = (divide,)

    env = Calc()
    env.reset({"prompt": "6/0=", "answer": "3"})
    assert env.step("<tool>divide(6,0)</tool>") == ("[error: ZeroDivisionError: division by zero]", None, False)
    assert env.step("<tool>divide(6,2)</tool>") == ("[3.0]", None, False)
    assert env.step("3") == (None, 1.0, True)
    assert (env.tool_calls, env.tool_errors) == (2, 1)


SLOW_TOOLS = '''
import time
from grpo_lm.lm.environments import ToolEnvironment


def nap(seconds: float) -> str:
    """Sleep, then answer.

    Args:
        seconds: how long to sleep
    """
    time.sleep(seconds)
    return "awake"


class Sleepy(ToolEnvironment):
    tools = (nap,)
'''


def test_the_configs_tool_timeout_applies_to_a_named_tool_environment(tiny_model_dir, sevens_jsonl, tmp_path):
    """``tool_timeout`` in the config is every ToolEnvironment's limit, a plug-in's (class default 2 s) included."""
    plugin = tmp_path / "sleepy.py"
    plugin.write_text(SLOW_TOOLS)
    cfg = GRPOConfig(**{**OLD_DEFAULTS, **dict(model_name_or_path=str(tiny_model_dir), dataset_name=str(sevens_jsonl), environment=f"{plugin}:Sleepy",
                     output_dir=str(tmp_path / "run"), max_steps=1, tool_timeout=0.25)})
    env = GRPOTrainer(args=cfg, log=lambda *a, **k: None).env()
    env.reset({"prompt": "7", "answer": "7"})
    assert env.tool_timeout == 0.25
    assert env.step("<tool>nap(1.0)</tool>") == ("[error: timeout after 0.25 s]", None, False)


def test_a_tool_that_cannot_be_described_is_refused_in_one_line(tiny_model_dir, sevens_jsonl, tmp_path):
    def untyped(x):  # noqa: ANN001, ANN202 - the point of the test
        return x

    with pytest.raises(ConfigError, match=r"^tools: 'untyped' cannot be described"):
        describe_tool(untyped)
    plugin = tmp_path / "bad_tools.py"
    plugin.write_text(NOT_DESCRIBED)
    done = launch("train", "--model_name_or_path", tiny_model_dir, "--dataset_name", sevens_jsonl, "--environment", f"{plugin}:Tools",
                  "--output_dir", tmp_path / "run", "--max_steps", 1)
    assert "tools: 'mystery' cannot be described" in one_line_error(done)
    assert not (tmp_path / "run").exists()  # refused before the output directory is made


def test_the_builtin_tool_addition_environment_calls_its_calculator():
    _, cls = load_environment("tool_addition")
    env = cls()
    env.reset({"prompt": "1234+5678=", "answer": "6912"})
    assert env.step("<tool>add(1234,5678)</tool>") == ("[6912]", None, False)
    assert env.step("6912") == (None, 1.0, True)
    _, guess = load_environment("guess_number")
    g = guess()
    g.reset({"prompt": "guess 1-15:", "answer": "9"})
    assert [g.step("--5"), g.step("8"), g.step("12"), g.step("9")] == [("number?;", 0.0, False), ("higher;", 0.0, False),
                                                                        ("lower;", 0.0, False), (None, 1 - 3 / 6, True)]


@pytest.mark.parametrize("fast", [False, True])
def test_every_turn_is_scored_as_it_was_sampled(tiny_model_dir, fast):
    """Greedy episodes of several turns, ragged and left-padded, observations in between: every model token is the
    argmax of one plain forward pass over prompt + whole transcript, and the trainer's scoring gives that pass's
    log-probs. A position or mask off by one between the decode loop and scoring would break both."""

    class Chatty:
        def reset(self, row):
            return ""

        def step(self, text):
            return "ok;" if len(text) % 2 else "go on;", 0.0, False

    model, tok = load_model_and_tokenizer(str(tiny_model_dir))
    # A few supervised steps teach the random model to end a turn after two random digits, after a prompt or an observation;
    # which digits stays close to uniform, so the greedy choice hangs on small differences in the context.
    gen = torch.Generator().manual_seed(0)
    digits, eos = [tok.convert_tokens_to_ids(c) for c in "0123456789"], tok.eos_token_id
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    for _ in range(40):
        d = torch.tensor(digits)[torch.randint(10, (16, 4), generator=gen)]  # [16, 4]
        q, ok = (torch.tensor([[tok.convert_tokens_to_ids(c) for c in s]] * 16) for s in ("q:", "ok;"))
        e = torch.full((16, 1), eos)
        seq = torch.cat([q, d[:, :2], e, ok, d[:, 2:], e], dim=1)
        opt.zero_grad()
        model(input_ids=seq, labels=seq).loss.backward()
        opt.step()
    model.eval()
    rows = [{"prompt": p} for p in ("q:", "q1:", "qq22:", "q:")]
    with torch.no_grad():
        rollout = run_episodes(model, tok, rows, Chatty, "chatty", max_turns=4, max_completion_length=4, max_transcript_length=40,
                               greedy=True, fast=fast).rollout
        trained = rollout.completion_mask.bool()
        assert int((rollout.attention_mask.bool() & ~trained).sum()) >= 3 * 4  # observations between the turns
        ids = torch.cat([rollout.prompt_ids, rollout.completion_ids], dim=1)
        mask = torch.cat([rollout.prompt_mask, rollout.attention_mask], dim=1)
        logits = model(input_ids=ids, attention_mask=mask, position_ids=position_ids_from_mask(mask)).logits
        logits = logits[:, rollout.prompt_ids.shape[1] - 1:-1].float()  # [B, T, V]: position i predicts completion token i
        assert (logits.argmax(-1) == rollout.completion_ids)[trained].all()
        expected = torch.log_softmax(logits, dim=-1).gather(-1, rollout.completion_ids.unsqueeze(-1)).squeeze(-1)
        logp, _ = token_logprobs(model, rollout.prompt_ids, rollout.prompt_mask, rollout.completion_ids, rollout.attend_mask, fast=fast)
    assert torch.allclose(logp[trained], expected[trained], atol=1e-5)


# --------------------------------------------------------------------------------- max_turns ----
def test_max_turns_caps_every_episode(tiny_model_dir):
    class Never:
        def reset(self, row):
            return ""

        def step(self, text):
            return "go;", 1.0, False

    model, tok = load_model_and_tokenizer(str(tiny_model_dir))
    torch.manual_seed(0)
    episodes = run_episodes(model, tok, [{"prompt": "q:"}] * 6, Never, "never", max_turns=3, max_completion_length=3, max_transcript_length=64,
                            min_new_tokens=3)  # no EOS before 3 tokens; a turn that never ends stops its episode
    for turns, reward, clipped in zip(episodes.turns, episodes.rewards, episodes.rollout.clipped.tolist()):
        model_turns = sum(t["role"] == "model" for t in turns)
        assert model_turns == (1 if clipped else 3) and reward == model_turns
        assert turns[-1]["role"] == "model"  # the last turn's observation is never appended


def test_max_turns_below_one_is_refused_in_one_line(tmp_path):
    with pytest.raises(ConfigError, match=r"^max_turns: must be >= 1"):
        GRPOConfig(max_turns=0)
    assert one_line_error(launch("train", "--max_turns", 0, "--output_dir", tmp_path / "run")).endswith("got 0")


def test_a_transcript_budget_past_the_models_context_is_refused_in_one_line(tiny_model_dir, sevens_jsonl, echo_env, tmp_path):
    done = launch(*train_args(tiny_model_dir, sevens_jsonl, echo_env, tmp_path / "run", 1, "--max_transcript_length", 200))
    line = one_line_error(done)
    assert line.startswith("grpo-lm train: error: max_transcript_length: train row ") and line.endswith("lower max_transcript_length")
    assert not (tmp_path / "run").exists()


# ------------------------------------------------------------------- a plug-in env, end to end ----
def test_a_plugin_environment_from_a_file_trains_and_writes_whole_transcripts(tiny_model_dir, sevens_jsonl, echo_env, tmp_path):
    out = tmp_path / "run"
    done = launch(*train_args(tiny_model_dir, sevens_jsonl, echo_env, out, 2))
    ok(done)
    rows = read_jsonl(out / "metrics.jsonl")
    assert [r["step"] for r in rows] == [1, 2]
    assert all(1 <= r["turns/mean"] <= 3 and r["tool_calls/mean"] == 0 for r in rows)
    logged = read_jsonl(out / "completions.jsonl")
    assert logged and all(r["completion"] == "".join(t["text"] for t in r["turns"]) for r in logged)
    assert {t["role"] for r in logged for t in r["turns"]} == {"model", "environment"}
    summary = json.loads((out / "summary.json").read_text())
    assert "turns/mean" in summary["final_eval"] and "reward_mean" in summary["final_eval"]
    # The last line names what was optimised, the environment's reward, and the episodes' turns and tool calls.
    before, after = summary["initial_eval"], summary["final_eval"]
    assert (f"rewards environment {before['reward_mean']:.3f} -> {after['reward_mean']:.3f}, turns {before['turns/mean']:.3f} -> "
            f"{after['turns/mean']:.3f}, tool calls 0.000 -> 0.000; 2 steps") in done.stdout


def test_environments_command_lists_the_builtins():
    done = launch("environments")
    ok(done)
    assert [line.split()[0] for line in done.stdout.splitlines()] == ["guess_number", "tool_addition"]


# --------------------------------------------------------------------- failure, then resume ----
def test_an_environment_failure_is_one_line_and_resume_matches_the_straight_run(tiny_model_dir, sevens_jsonl, echo_env, tmp_path):
    """Step 3's first reset raises (4 held-out episodes, then 8 per step): one line naming the environment, the row and
    the turn; checkpoint-2 is intact, and --resume from it gives the straight run's per-step rewards."""
    straight, broken = tmp_path / "straight", tmp_path / "broken"
    ok(launch(*train_args(tiny_model_dir, sevens_jsonl, echo_env, straight, 4, "--save_steps", 2)))
    done = launch(*train_args(tiny_model_dir, sevens_jsonl, echo_env, broken, 4, "--save_steps", 2), ECHO_FAIL_AFTER_RESETS="20")
    line = one_line_error(done)
    assert f"environment '{echo_env}:Echo' raised RuntimeError in reset on row 'q" in line and "at turn 0: the echo server went away" in line
    assert [c.name for c in list_checkpoints(broken)] == ["checkpoint-2"]
    ok(launch(*train_args(tiny_model_dir, sevens_jsonl, echo_env, broken, 4, "--save_steps", 2, "--resume")))
    a, b = read_jsonl(straight / "metrics.jsonl"), read_jsonl(broken / "metrics.jsonl")
    assert [r["step"] for r in b] == [1, 2, 3, 4]
    for ra, rb in zip(a, b):
        for key in ("reward", "rewards/environment/mean", "turns/mean", "loss"):
            assert ra[key] == pytest.approx(rb[key], rel=1e-5, abs=1e-6), (ra["step"], key)


# ------------------------------------------------------------------------------ two processes ----
def test_two_processes_play_the_episodes_of_one_with_accumulation(tiny_model_dir, sevens_jsonl, echo_env, tmp_path):
    """``torchrun --nproc_per_node 2 grpo-lm train`` with a plug-in environment, on the default device: one run whose
    per-step episode rewards, turns and loss, and final weights, are those of one process with 2 accumulation steps."""
    one, two = tmp_path / "one", tmp_path / "two"
    ok(launch(*train_args(tiny_model_dir, sevens_jsonl, echo_env, one, 2, "--gradient_accumulation_steps", 2)))
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", str(GRPO_LM)]
    done = subprocess.run([*torchrun, *map(str, train_args(tiny_model_dir, sevens_jsonl, echo_env, two, 2))], capture_output=True,
                          text=True, timeout=600, env={**os.environ, "OMP_NUM_THREADS": "1", "PET_MASTER_PORT": free_port()})
    ok(done)
    assert done.stdout.count("on 2 process(es)") == 1 and done.stdout.count("Held-out accuracy: initial") == 1
    a, b = read_jsonl(one / "metrics.jsonl"), read_jsonl(two / "metrics.jsonl")
    assert [r["step"] for r in b] == [1, 2]
    for ra, rb in zip(a, b):
        assert ra["completions_sampled"] == rb["completions_sampled"] == ra["step"] * 8  # both processes' episodes counted
        for key in ("reward", "rewards/environment/mean", "turns/mean", "loss", "grad_norm"):
            assert ra[key] == pytest.approx(rb[key], rel=1e-5, abs=1e-6), (ra["step"], key)
    wa, wb = (load_file(d / "final" / "model.safetensors") for d in (one, two))
    assert max(float((wa[k] - wb[k]).abs().max()) for k in wa) < 1e-6
    logged = read_jsonl(two / "completions.jsonl")
    assert logged and all(r["completion"] == "".join(t["text"] for t in r["turns"]) for r in logged)
