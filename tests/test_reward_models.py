"""Reward models as reward functions (TRL's ``reward_funcs`` entries that are models): the strings they score, batches equal to
rows one by one, mixed with functions and weights, the CLI's model directories, the one-line refusals, and a training run.
A tiny 2-layer Llama sequence classifier with the built-in model's character tokenizer stands in for a reward model."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from datasets import Dataset
from support import quiet
from transformers import AutoTokenizer, LlamaConfig, LlamaForSequenceClassification

from grpo_lm import ConfigError, GRPOConfig, GRPOTrainer
from grpo_lm.lm.reward_models import RewardModel, RewardModelOptions, load_reward_model, reward_set
from grpo_lm.lm.tiny_model import build_tokenizer

CLI = str(Path(sys.executable).with_name("grpo-lm"))


def reward_model(num_labels: int = 1, seed: int = 0) -> LlamaForSequenceClassification:
    """A random 2-layer, width-32 Llama with a sequence-classification head, sized for the built-in tokenizer."""
    tokenizer = build_tokenizer()
    torch.manual_seed(seed)
    return LlamaForSequenceClassification(LlamaConfig(
        vocab_size=len(tokenizer), hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
        num_key_value_heads=2, max_position_embeddings=128, num_labels=num_labels, pad_token_id=tokenizer.pad_token_id))


def save(path: Path, num_labels: int = 1, tokenizer: bool = True) -> Path:
    reward_model(num_labels).save_pretrained(path)
    if tokenizer:
        build_tokenizer().save_pretrained(path)
    return path


@pytest.fixture(scope="session")
def rm_dir(tmp_path_factory) -> Path:
    """A reward model saved like a hub checkpoint, its tokenizer beside it; its metrics name is the directory's, ``rm``."""
    return save(tmp_path_factory.mktemp("models") / "rm")


def one_by_one(model: LlamaForSequenceClassification, tokenizer, text: str) -> float:
    """The logit at the text's last token, with no padding and no special tokens added: the reference score."""
    ids = torch.tensor([tokenizer(text, add_special_tokens=False)["input_ids"]])
    with torch.no_grad():
        return float(model(input_ids=ids).logits[0, 0])


def test_reward_model_scores_prompt_plus_completion_in_batches_equal_to_one_by_one(rm_dir):
    """Plain text is prompt + completion; 5 rows of different lengths in batches of 2 (three forwards, right-padded) score as
    each row alone, and the model is frozen, in eval mode."""
    rewards = reward_set([str(rm_dir)], options=RewardModelOptions(batch_size=2))
    rm = rewards.funcs[0]
    assert isinstance(rm, RewardModel) and rewards.names == ["rm"]
    assert not rm.model.training and not any(p.requires_grad for p in rm.model.parameters())
    prompts = ["1+1=", "12+30=", "7+8=", "99+99=", "0+0="]
    completions = ["2", "42", "15<eos>", "198198198", ""]
    assert rm.texts(prompts, completions) == ["1+1=2", "12+30=42", "7+8=15<eos>", "99+99=198198198", "0+0="]
    shapes: list[tuple[int, ...]] = []
    hook = rm.model.register_forward_pre_hook(lambda _m, _a, kw: shapes.append(tuple(kw["input_ids"].shape)), with_kwargs=True)
    total, per_func = rewards.score(prompts, completions, None, {}, {"step": 0})
    hook.remove()
    assert shapes == [(2, 8), (2, 15), (1, 4)]  # 2 rows, 2 rows, then the last one, each padded to its batch's longest
    expected = [one_by_one(rm.model, rm.tokenizer, p + c) for p, c in zip(prompts, completions)]
    assert per_func["rm"] == pytest.approx(expected, abs=1e-5)
    assert total.tolist() == pytest.approx(expected, abs=1e-5)
    assert len(set(expected)) == 5  # the rows do differ, so a row scored in another's place would show


def test_conversations_are_scored_through_the_reward_tokenizers_chat_template(rm_dir):
    """TRL's rendering: the prompt's messages and the completion's, through the chat template (no generation prompt)."""
    rm = reward_set([str(rm_dir)]).funcs[0]
    prompts = [[{"role": "system", "content": "Be brief."}, {"role": "user", "content": "What is 2+3?"}],
               [{"role": "user", "content": "What is 10+10?"}]]
    completions = [[{"role": "assistant", "content": "5"}], [{"role": "assistant", "content": "20", "tool_calls": None}]]
    texts = ["<|system|>Be brief.<|user|>What is 2+3?<|assistant|>5<eos>", "<|user|>What is 10+10?<|assistant|>20<eos>"]
    assert rm.texts(prompts, completions) == texts
    assert rm(prompts=prompts, completions=completions) == pytest.approx([one_by_one(rm.model, rm.tokenizer, t) for t in texts], abs=1e-5)
    rm.tokenizer.chat_template = None
    with pytest.raises(ValueError, match="tokenizer of reward model 'rm' has no chat template"):
        rm(prompts=prompts, completions=completions)


def test_a_loaded_model_mixes_with_a_function_under_the_weights(tmp_path):
    """A loaded model with its tokenizer in reward_processing_classes (None for the function): total = 0.5 rm + 2 length."""
    model = reward_model(seed=1)
    model.config._name_or_path = "org/my-reward-model"

    def length(completions, **kwargs):
        return [float(len(c)) for c in completions]

    rewards = reward_set([model, length], [0.5, 2.0], processing_classes=[build_tokenizer(), None])
    assert rewards.names == ["my-reward-model", "length"]  # TRL's name: the last part of the model's name_or_path
    total, per_func = rewards.score(["3+4=", "5+5="], ["7", "100"], None, {}, {"step": 0})
    tokenizer = rewards.funcs[0].tokenizer
    scores = [one_by_one(model, tokenizer, "3+4=7"), one_by_one(model, tokenizer, "5+5=100")]
    assert per_func == {"my-reward-model": pytest.approx(scores, abs=1e-5), "length": [1.0, 3.0]}
    assert total.tolist() == pytest.approx([0.5 * scores[0] + 2.0, 0.5 * scores[1] + 6.0], abs=1e-5)


def test_a_tokenizer_without_a_pad_token_pads_with_eos_and_the_model_pools_before_it(rm_dir):
    """TRL's fix-up: EOS becomes the pad token, and the model's pad_token_id follows it (it scores the last non-pad token)."""
    tokenizer = AutoTokenizer.from_pretrained(rm_dir)
    tokenizer.pad_token = None
    rm = load_reward_model(reward_model(), tokenizer, RewardModelOptions(), "entry 0")
    assert rm.tokenizer.pad_token == "<eos>" and rm.model.config.pad_token_id == rm.tokenizer.eos_token_id
    assert rm(prompts=["1+2=", "10+20="], completions=["3", "30"]) == pytest.approx(
        [one_by_one(rm.model, rm.tokenizer, "1+2=3"), one_by_one(rm.model, rm.tokenizer, "10+20=30")], abs=1e-5)


@pytest.mark.parametrize("call, message", [
    (lambda: reward_set([reward_model(num_labels=2)], processing_classes=build_tokenizer()),
     "reward_funcs: reward model 'LlamaForSequenceClassification' (LlamaForSequenceClassification) has num_labels 2; a reward "
     "model is a sequence-classification model with num_labels=1"),
    (lambda: reward_set([reward_model()]),
     "reward_processing_classes: reward model 'LlamaForSequenceClassification' has no name_or_path to load a tokenizer from"),
    (lambda: reward_set([reward_model(), "exact_match"], processing_classes=[build_tokenizer()]),
     "reward_processing_classes: 1 given for 2 reward functions; give one per entry of reward_funcs, None for a function"),
    (lambda: reward_set(["exact_match"], processing_classes=[build_tokenizer()]),
     "reward_processing_classes: entry 0 is a tokenizer for exact_match, which is a reward function, not a model; give None there"),
    (lambda: reward_set(["exact_match", "no_such_reward"]), "reward_funcs: unknown reward function 'no_such_reward'; accepted: a "
     "registered reward function (char_credit, "),
    (lambda: reward_set([str(Path(__file__))]), f"reward_funcs: '{__file__}' is a file, neither a reward function nor a model directory; "
     "accepted: "),
    (lambda: reward_set([str(Path(__file__).parent)]), f"reward_funcs: '{Path(__file__).parent}' is a directory with no config.json, "
     "so not a saved model; accepted: a registered reward function (char_credit, "),
    (lambda: reward_set(["./no/such"]), "reward_funcs: no such model directory './no/such'; accepted: "),
])
def test_bad_reward_models_in_python_are_one_line_config_errors(call, message):
    with pytest.raises(ConfigError) as info:
        call()
    assert str(info.value).startswith(message) and "\n" not in str(info.value), str(info.value)


def test_a_causal_lm_directory_is_not_a_reward_model(tiny_model_dir):
    """AutoModelForSequenceClassification would give it a fresh, random head: refused, naming the missing weight."""
    with pytest.raises(ConfigError, match=r"is not a trained reward model \(score.weight not in its weights: a causal LM\?\)"):
        reward_set([str(tiny_model_dir)])


def run_cli(*flags: str) -> subprocess.CompletedProcess:
    return subprocess.run([CLI, "train", *flags], capture_output=True, text=True)


@pytest.mark.parametrize("make, message", [
    (lambda d: save(d / "two", num_labels=2), "has num_labels 2; a reward model is a sequence-classification model with num_labels=1"),
    (lambda d: save(d / "bare", tokenizer=False), "reward_processing_classes: reward model 'bare' has no tokenizer (none could be loaded"),
])
def test_the_console_script_refuses_a_bad_reward_model_in_one_line_and_writes_nothing(tmp_path, tiny_model_dir, sevens_jsonl, make,
                                                                                       message):
    done = run_cli("--model_name_or_path", str(tiny_model_dir), "--dataset_name", str(sevens_jsonl), "--reward_funcs",
                   str(make(tmp_path)), "--output_dir", str(tmp_path / "run"), "--max_steps", "1")
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert message in done.stderr, done.stderr
    assert not (tmp_path / "run").exists()


def test_the_console_script_trains_on_a_reward_model_directory(tmp_path, tiny_model_dir, sevens_jsonl, rm_dir):
    out = tmp_path / "run"
    done = run_cli("--model_name_or_path", str(tiny_model_dir), "--dataset_name", str(sevens_jsonl), "--reward_funcs", f"{rm_dir},exact_match",
                   "--reward_weights", "1,0.5", "--output_dir", str(out), "--max_steps", "2", "--num_generations",
                   "2", "--prompts_per_step", "2", "--max_completion_length", "3", "--num_eval_prompts", "4", "--save_steps", "0")
    assert done.returncode == 0, done.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["rewards"] == ["rm", "exact_match"] and summary["config"]["reward_funcs"] == [str(rm_dir), "exact_match"]
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert all(isinstance(r["rewards/rm/mean"], float) for r in rows) and "rewards/rm/mean" in summary["final_eval"]


def test_a_training_run_scores_with_a_frozen_reward_model_on_the_runs_device(tmp_path, tiny_model_dir):
    """The API with a loaded model and its tokenizer: the model's weights are the same after training, it scored every row
    (its per-function metric), and it lives on the accelerator's device."""
    model = reward_model(seed=2)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    cfg = GRPOConfig(output_dir=str(tmp_path / "run"), max_steps=2, num_generations=2, prompts_per_step=2, max_completion_length=3,
                     num_eval_prompts=4, save_steps=0, micro_batch_size=3, logging_steps=1)
    trainer = GRPOTrainer(model=str(tiny_model_dir), reward_funcs=[model, "exact_match"], args=cfg, reward_processing_classes=[
        build_tokenizer(), None], train_dataset=Dataset.from_list([{"prompt": f"{i}+1=", "answer": str(i + 1)} for i in range(20)]),
        log=quiet)
    assert trainer.rewards.funcs[0].options.batch_size == 3
    summary = trainer.train()
    name = "LlamaForSequenceClassification"  # a model built in memory has no name_or_path: its class names it
    assert summary["rewards"] == summary["config"]["reward_funcs"] == [name, "exact_match"]
    assert next(model.parameters()).device == trainer.accelerator.device
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == 2 and all(isinstance(r[f"rewards/{name}/mean"], float) for r in rows)


@pytest.mark.slow
def test_trl_scores_the_same_completions_the_same(rm_dir):
    """TRL 1.20's ``GRPOTrainer._calculate_rewards`` on a minimal trainer object, given the same reward model: the same rewards,
    plain and conversational, within float tolerance."""
    from types import SimpleNamespace

    from accelerate import Accelerator
    from transformers import TrainerState
    from trl import GRPOTrainer as TRLTrainer

    rm = reward_set([str(rm_dir)]).funcs[0]
    trl = object.__new__(TRLTrainer)
    trl.__dict__.update(accelerator=Accelerator(cpu=True), args=SimpleNamespace(device=torch.device("cpu"), report_to=[]),
                        is_deepspeed_enabled=False, state=TrainerState(), reward_funcs=[rm.model], reward_processing_classes=[rm.tokenizer],
                        reward_func_names=["rm"], environments=None, chat_template_kwargs={}, _log_completion_extra=None, _log_metric=None)
    plain = (["1+1=", "12+30=", "7+8=", "99+99="], ["2", "42", "15", "1981"])
    chat = ([[{"role": "user", "content": f"What is {a}+{a}?"}] for a in (3, 40, 7)],
            [[{"role": "assistant", "content": c}] for c in ("6", "80", "fourteen")])
    for prompts, completions in (plain, chat):
        theirs = trl._calculate_rewards([{"prompt": p} for p in prompts], prompts, completions, [[0]] * len(prompts))
        ours = rm(prompts=prompts, completions=completions)
        assert ours == pytest.approx(theirs[:, 0].tolist(), abs=1e-5)
