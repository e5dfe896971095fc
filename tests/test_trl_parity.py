"""The differences at equal settings with TRL 1.20 that docs/trl.md lists as removed, each at its edge: the BOS of text
prompts, weight decay's exempt parameters, dr_grpo's constant in episodes, GSPO's clip fractions over sequences, TRL's
clip extremes and terminated lengths, the logged learning rate and gradient norm of the last update, ``parse_response``,
``metric_for_best_model`` with transformers' ``EarlyStoppingCallback``, and a reward model's chat template checked before
anything is written. Values are derived by hand in the comments."""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path

import pytest
import torch
from accelerate import Accelerator
from datasets import Dataset, DatasetDict
from support import OLD_DEFAULTS, quiet
from tokenizers import processors
from transformers import (
    EarlyStoppingCallback,
    GPT2Config,
    GPT2LMHeadModel,
    LlamaConfig,
    LlamaForSequenceClassification,
    Qwen3Config,
    Qwen3ForCausalLM,
    Trainer,
)

from grpo_lm import ConfigError, GRPOConfig, GRPOTrainer
from grpo_lm.lm.chat import parsed_responses, reward_completions
from grpo_lm.lm.episodes import run_episodes
from grpo_lm.lm.generation import Rollout, sample
from grpo_lm.lm.models import add_lora_adapter, load_model_and_tokenizer
from grpo_lm.lm.preparation import check_prompt_lengths
from grpo_lm.lm.run_log import RunLog
from grpo_lm.lm.tiny_model import build_model, build_tokenizer
from grpo_lm.lm.update import Updater, build_optimizer, clip_extremes, decay_exempt
from grpo_lm.losses import policy_loss

# ------------------------------------------------------------------------------------------- BOS ----


def bos_tokenizer():
    """The built-in character tokenizer with a BOS ``<s>`` that it puts first, as a Llama tokenizer does."""
    tokenizer = build_tokenizer()
    tokenizer.add_special_tokens({"bos_token": "<s>"})
    tokenizer.backend_tokenizer.post_processor = processors.TemplateProcessing(single="<s> $A", special_tokens=[("<s>", tokenizer.bos_token_id)])
    return tokenizer


def unpadded(rollout: Rollout, i: int) -> list[int]:
    return rollout.prompt_ids[i][rollout.prompt_mask[i].bool()].tolist()


class OneTurn:
    """An environment whose episode is one model turn."""

    def reset(self, row):
        return ""

    def step(self, text):
        return None, 1.0, True


def test_text_prompts_start_with_the_tokenizers_bos_and_chat_prompts_with_what_the_template_writes():
    tokenizer = bos_tokenizer()
    model = build_model(tokenizer, seed=0)
    bos, chars = tokenizer.bos_token_id, (lambda text: tokenizer(text, add_special_tokens=False)["input_ids"])
    # TRL's processing_class(text=prompts): BOS, then the characters (each row left-padded to the widest, BOS included).
    text = sample(model, tokenizer, ["1+2=", "11+22="], max_completion_length=2, greedy=True)
    assert [unpadded(text, 0), unpadded(text, 1)] == [[bos, *chars("1+2=")], [bos, *chars("11+22=")]]
    grouped = sample(model, tokenizer, ["1+2="] * 2, max_completion_length=2, group_size=2)  # the one-tokenization-per-group path
    assert unpadded(grouped, 1) == [bos, *chars("1+2=")]
    # A conversation: the template's text alone (this template writes no BOS), as apply_chat_template(tokenize=True).
    chat = sample(model, tokenizer, [[{"role": "user", "content": "1+2="}]], max_completion_length=2, greedy=True)
    assert unpadded(chat, 0) == chars("<|user|>1+2=<|assistant|>")
    # A text episode's prompt too.
    episodes = run_episodes(model, tokenizer, [{"prompt": "1+2="}], OneTurn, "one_turn", max_turns=1, max_completion_length=2,
                            max_transcript_length=4, greedy=True)
    assert unpadded(episodes.rollout, 0) == [bos, *chars("1+2=")]
    # The built-in tokenizer adds nothing, so the toy runs' prompts are the same ids as before.
    plain = build_tokenizer()
    assert plain("1+2=")["input_ids"] == plain("1+2=", add_special_tokens=False)["input_ids"]


def test_the_prompt_length_check_counts_the_bos():
    # 120 characters + BOS = 121 tokens; the model's context is 128: 7 completion tokens fit, 8 do not (without BOS they would).
    tokenizer = bos_tokenizer()
    model = build_model(tokenizer, seed=0)
    data = DatasetDict(train=Dataset.from_list([{"prompt": "x" * 120}]), test=Dataset.from_list([]))
    check_prompt_lengths(model, tokenizer, data, None, 7)
    with pytest.raises(ConfigError, match="121-token prompt, which with 8 completion tokens passes the model's 128-token context"):
        check_prompt_lengths(model, tokenizer, data, None, 8)
    check_prompt_lengths(model, build_tokenizer(), data, None, 8)


# ---------------------------------------------------------------------------------- weight decay ----


def test_weight_decay_leaves_out_biases_and_norm_weights_as_transformers_trainer():
    gpt2 = GPT2LMHeadModel(GPT2Config(n_layer=1, n_embd=8, n_head=2, vocab_size=16, n_positions=8, bos_token_id=None, eos_token_id=None))
    # Every bias, and the LayerNorms' weights, which only their module type exempts (no name pattern matches ln_1).
    layer = "transformer.h.0."
    assert decay_exempt(gpt2) == {f"{layer}ln_1.weight", f"{layer}ln_1.bias", f"{layer}attn.c_attn.bias", f"{layer}attn.c_proj.bias",
                                  f"{layer}ln_2.weight", f"{layer}ln_2.bias", f"{layer}mlp.c_fc.bias", f"{layer}mlp.c_proj.bias",
                                  "transformer.ln_f.weight", "transformer.ln_f.bias"}
    qwen3 = Qwen3ForCausalLM(Qwen3Config(num_hidden_layers=1, hidden_size=8, intermediate_size=16, num_attention_heads=2,
                                         num_key_value_heads=1, head_dim=4, vocab_size=16))
    # RMSNorms by name: layernorm, (^|.)norm(.|$) and _norm(.|$); no biases in Qwen3.
    layer = "model.layers.0."
    assert decay_exempt(qwen3) == {f"{layer}input_layernorm.weight", f"{layer}post_attention_layernorm.weight",
                                   f"{layer}self_attn.q_norm.weight", f"{layer}self_attn.k_norm.weight", "model.norm.weight"}
    for model in (gpt2, qwen3):  # transformers' own rule (its method does not read self)
        names = {n for n, _ in model.named_parameters()}
        assert decay_exempt(model) == names - set(Trainer.get_decay_parameter_names(None, model))


def test_the_optimizer_decays_only_the_other_parameters():
    model = Qwen3ForCausalLM(Qwen3Config(num_hidden_layers=1, hidden_size=8, intermediate_size=16, num_attention_heads=2,
                                         num_key_value_heads=1, head_dim=4, vocab_size=16))
    named = dict(model.named_parameters())
    exempt = decay_exempt(model)
    optimizer, _ = build_optimizer(GRPOConfig(weight_decay=0.1, learning_rate=0.5, lr_scheduler_type="constant"), model,
                                   fused=False)
    decayed, kept = optimizer.param_groups
    assert (decayed["weight_decay"], kept["weight_decay"]) == (0.1, 0.0)
    assert {id(p) for p in kept["params"]} == {id(named[n]) for n in exempt}
    assert {id(p) for p in decayed["params"]} == {id(p) for n, p in named.items() if n not in exempt}
    # One step with zero gradients: Adam's update is 0, so a decayed weight is scaled by 1 - lr * wd = 0.95, an exempt one kept.
    before = {n: p.detach().clone() for n, p in named.items()}
    for p in model.parameters():
        p.grad = torch.zeros_like(p)
    optimizer.step()
    for n, p in named.items():
        assert torch.allclose(p, before[n] * (1.0 if n in exempt else 0.95)), n
    assert len(build_optimizer(GRPOConfig(), model, fused=False)[0].param_groups) == 1  # weight_decay 0: nothing to exempt


def test_under_lora_the_adapters_weights_decay(tiny_model_dir):
    # peft's lora_A / lora_B weights match no pattern; the frozen base's norms are not trained: one group, all decayed.
    model, _ = load_model_and_tokenizer(str(tiny_model_dir))
    model = add_lora_adapter(model, r=2, alpha=4, dropout=0.0, target_modules=["q_proj"])
    [group] = build_optimizer(GRPOConfig(weight_decay=0.1, lr_scheduler_type="constant"), model, fused=False)[0].param_groups
    trained = [n for n, p in model.named_parameters() if p.requires_grad]
    assert group["weight_decay"] == 0.1 and len(group["params"]) == len(trained) == 2 * 4  # A and B of q_proj in 4 layers
    assert all(".lora_" in n for n in trained) and not decay_exempt(model) & set(trained)


# ------------------------------------------------------------------------ clip statistics ----


def test_gspo_clip_fractions_count_sequences_and_token_level_counts_tokens():
    # Sequence 0: 3 tokens at log-ratio 0.5 (s = e^0.5 > 1.2, A > 0: clipped above); sequence 1: 1 token at ratio 1.
    logp = torch.tensor([[0.5, 0.5, 0.5], [0.0, 0.0, 0.0]])
    mask, adv = torch.tensor([[1.0, 1.0, 1.0], [1.0, 0.0, 0.0]]), torch.tensor([1.0, 1.0])
    seq = policy_loss(logp, torch.zeros(2, 3), adv, mask, importance_sampling_level="sequence")
    assert (seq.clip_high, seq.clip_count) == (0.5, 2.0)  # TRL: 1 of 2 sequences (token-weighted it would be 3/4)
    assert seq.seq_clip_high.tolist() == [1.0, 0.0]
    token = policy_loss(logp, torch.zeros(2, 3), adv, mask)
    assert (token.clip_high, token.clip_count) == (0.75, 4.0)  # 3 of 4 tokens
    # Per sequence: [1/2 tokens low-clipped, no tokens (left out of min and max), 1/1] with A < 0 and ratios e^-0.5, 1, e^-0.5.
    logp = torch.tensor([[-0.5, 0.0], [0.0, 0.0], [-0.5, 0.0]])
    out = policy_loss(logp, torch.zeros(3, 2), -torch.ones(3), torch.tensor([[1.0, 1.0], [0.0, 0.0], [1.0, 0.0]]))
    assert out.seq_clip_low[0] == 0.5 and out.seq_clip_low[1].isnan() and out.seq_clip_low[2] == 1.0
    acc = Accelerator(cpu=True)
    assert clip_extremes(acc, out.seq_clip_low, out.seq_clip_high) == (0.5, 0.0)  # TRL's nanmin of the lows, nanmax of the highs
    assert clip_extremes(acc, torch.tensor([math.nan]), torch.tensor([math.nan])) == (math.inf, -math.inf)


# --------------------------------------------------------------- the update's logged values ----


def updater(model_dir: Path, episodes: bool = False, **options) -> tuple[Updater, Rollout, list[float]]:
    """An Updater over the tiny model (as the trainer wires it), a hand-made 2-row rollout, and the grad norms it measures."""
    cfg = GRPOConfig(**{"num_generations": 2, "prompts_per_step": 1, "max_completion_length": 4, "max_transcript_length": 8,
                        "max_steps": 1, "loss_type": "dr_grpo", **options})
    model, _ = load_model_and_tokenizer(str(model_dir))
    acc = Accelerator(cpu=True)
    norms: list[float] = []
    clip = acc.clip_grad_norm_

    def spy(*args, **kwargs):
        norms.append(float(clip(*args, **kwargs)))
        return norms[-1]

    acc.clip_grad_norm_ = spy  # type: ignore[method-assign]
    optimizer, scheduler = build_optimizer(cfg, model, fused=False)
    autocast = functools.partial(torch.autocast, "cpu", dtype=torch.bfloat16, enabled=False)
    up = Updater(cfg, acc, model, None, optimizer, scheduler, [p for p in model.parameters() if p.requires_grad], autocast,
                 sharded=False, fast=True, prompt_group_size=1, episodes=episodes)
    rollout = Rollout(prompt_ids=torch.tensor([[20, 21], [20, 21]]), prompt_mask=torch.ones(2, 2, dtype=torch.long),
                      completion_ids=torch.tensor([[22, 23, 24], [22, 0, 0]]), completion_mask=torch.tensor([[1, 1, 1], [1, 0, 0]]),
                      texts=["", ""], clipped=torch.tensor([False, False]))
    return up, rollout, norms


def test_dr_grpo_divides_an_episodes_loss_by_the_transcripts_cap(tiny_model_dir):
    # On-policy the ratio is 1, so each token's loss is -A: -1 * 3 tokens + 1 * 1 token = -2, over B * T = 2 * T, where T is
    # max_completion_length (4) for sampled completions and the whole transcript's cap, max_transcript_length (8), for episodes.
    for episodes, cap in ((False, 4), (True, 8)):
        up, rollout, _ = updater(tiny_model_dir, episodes=episodes, learning_rate=1e-8)
        assert up.optimize(rollout, torch.tensor([1.0, -1.0]))["loss"] == pytest.approx(-2 / (2 * cap)), episodes


def test_learning_rate_and_grad_norm_are_the_last_updates_as_trainer_logs_them(tiny_model_dir):
    # Two optimizer steps on one round (mu = 2), linear decay over max_steps = 2 steps: they run at 1e-2 and 0.5e-2.
    up, rollout, norms = updater(tiny_model_dir, learning_rate=1e-2, num_iterations=2, lr_scheduler_type="linear", max_steps=2)
    first, second = (up.optimize(rollout, torch.tensor([1.0, -1.0])) for _ in range(2))
    assert (first["learning_rate"], second["learning_rate"]) == pytest.approx((1e-2, 5e-3))  # each read before the scheduler steps
    assert len(norms) == 2 and norms[0] != norms[1] and (first["grad_norm"], second["grad_norm"]) == tuple(norms)  # each its own


# ------------------------------------------------------------------------------ metrics rows ----


def test_terminated_lengths_epoch_and_the_last_updates_values_in_a_logging_window(tmp_path):
    cfg = GRPOConfig(num_generations=2, prompts_per_step=2, logging_steps=2)
    log = RunLog(cfg, tmp_path, tokenizer=None, reward_names=["r"], has_answers=False, own_rewards=True, is_main=True, log=quiet)
    batch = {"rewards": torch.tensor([1.0, 0.0, 0.0, 2.0]), "advantages": torch.zeros(4), "per_func": {"r": [1.0, 0.0, 0.0, 2.0]},
             "lengths": torch.tensor([1.0, 2.0, 3.0, 4.0]), "clipped": torch.tensor([False, False, False, True]), "sampling_stats": {}}
    first = log.step_metrics(batch, {"loss": 1.0, "grad_norm": 4.0, "learning_rate": 2e-3}, step=1, completions_sampled=4,
                             num_tokens=10, epoch=0.25, step_time=0.5, peak_mb=1.0)
    # TRL's terminated lengths: the three that ended with EOS (1, 2, 3), not the clipped 4.
    assert [first[f"completions/{k}_terminated_length"] for k in ("mean", "min", "max")] == [2.0, 1.0, 3.0]
    none_ended = {**batch, "clipped": torch.ones(4, dtype=torch.bool)}
    second = log.step_metrics(none_ended, {"loss": 3.0, "grad_norm": 8.0, "learning_rate": 1e-3}, step=2, completions_sampled=8,
                              num_tokens=20, epoch=0.5, step_time=0.5, peak_mb=1.0)
    assert [second[f"completions/{k}_terminated_length"] for k in ("mean", "min", "max")] == [0.0, 0.0, 0.0]  # none: TRL's zeros
    log.add(first)
    log.add(second)
    log.write_metrics(step=2)
    [row] = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    # The window's mean loss; the last update's grad_norm and learning rate, and the epoch where the window ends, as Trainer logs.
    assert (row["loss"], row["grad_norm"], row["learning_rate"], row["epoch"]) == (2.0, 8.0, 1e-3, 0.5)
    assert row["completions/mean_terminated_length"] == 1.0  # a mean over the window, as the other metrics


# --------------------------------------------------------------------------- parse_response ----

RESPONSE_TEMPLATE = {"defaults": {"role": "assistant"}, "start_anchor": "<|assistant|>", "fields": {
    "reasoning_content": {"open": "<think>", "close_pattern": r"</think>\s*", "content": "text"},
    "tool_calls": {"open_pattern": r"<tool_call>", "close_pattern": r"</tool_call>\s*", "repeats": True, "content": "json",
                   "transform": {"type": "function", "function": "{content}"}},
    "content": {"close_pattern": r"<eos>\s*", "content": "text", "content_args": {"strip": False}}}}
"""A response template for the built-in tokenizer's chat template, laid out as TRL's for Qwen3: reasoning, tool calls, content."""
COMPLETIONS = ["<think>hmm</think>4<eos>", "4<eos>", "<think>unfinished", '<tool_call>{"name": "add", "arguments": {"a": 1}}</tool_call><eos>',
               '<tool_call>{"name": </tool_call><eos>', '<tool_call>{"arguments": {}}</tool_call><eos>']


def parsing_tokenizer():
    tokenizer = build_tokenizer()
    tokenizer.response_template = RESPONSE_TEMPLATE
    return tokenizer


def test_parse_response_splits_reasoning_and_tool_calls_and_falls_back_to_the_text():
    tokenizer = parsing_tokenizer()
    prefix = tokenizer.apply_chat_template([{"role": "user", "content": "2+2="}], add_generation_prompt=True, tokenize=True,
                                           return_dict=True)["input_ids"]
    ids = [tokenizer(text, add_special_tokens=False)["input_ids"] for text in COMPLETIONS]
    assert parsed_responses(tokenizer, [prefix] * len(ids), ids) == [
        {"role": "assistant", "reasoning_content": "hmm", "content": "4"},
        {"role": "assistant", "content": "4"},
        {"role": "assistant", "reasoning_content": "unfinished", "content": ""},  # cut off while thinking: content "" as TRL
        {"role": "assistant", "tool_calls": [{"type": "function", "function": {"name": "add", "arguments": {"a": 1}}}], "content": ""},
        {"role": "assistant", "content": '<tool_call>{"name": </tool_call>'},  # bad JSON: the decoded text
        {"role": "assistant", "content": '<tool_call>{"arguments": {}}</tool_call>'},  # a call without a name: the text too
    ]


def test_rewards_of_a_conversation_get_the_parsed_message_where_the_tokenizer_has_a_response_template():
    tokenizer = parsing_tokenizer()
    model = build_model(tokenizer, seed=0)
    prompts = [[{"role": "user", "content": "2+2="}]] * 2
    rollout = sample(model, tokenizer, prompts, max_completion_length=3, greedy=True)
    prefix = tokenizer.apply_chat_template(prompts[0], add_generation_prompt=True, tokenize=True, return_dict=True)["input_ids"]
    assert rollout.responses == parsed_responses(tokenizer, [prefix] * 2, rollout.completion_id_lists())
    assert reward_completions(prompts, rollout.texts, rollout.responses) == [[m] for m in rollout.responses]
    assert sample(model, tokenizer, ["2+2="], max_completion_length=3, greedy=True).responses is None  # text: the texts are the completions
    assert sample(model, build_tokenizer(), prompts, max_completion_length=3, greedy=True).responses is None  # no template: TRL's content


@pytest.mark.slow
def test_parse_response_is_trls():
    from trl.chat_template_utils import parse_response

    tokenizer = parsing_tokenizer()
    prefix = tokenizer.apply_chat_template([{"role": "user", "content": "2+2="}], add_generation_prompt=True, tokenize=True,
                                           return_dict=True)["input_ids"]
    for text in COMPLETIONS:
        ids = tokenizer(text, add_special_tokens=False)["input_ids"]
        assert parsed_responses(tokenizer, [prefix], [ids]) == [parse_response(tokenizer, ids, prefix=prefix, tools=[])], text


# ----------------------------------------------------------------------- best metric, early stop ----


def constant(completions, **kwargs):
    """0.5 for every completion: the held-out reward_mean never improves."""
    return [0.5] * len(completions)


def early_config(out: Path, data: Path, **overrides) -> GRPOConfig:
    base = {**OLD_DEFAULTS, **dict(dataset_name=str(data), output_dir=str(out), num_generations=2, prompts_per_step=2, max_completion_length=2,
                                   max_steps=6, num_eval_prompts=2, eval_strategy="steps", eval_steps=1, save_steps=100,
                                   log_completions_steps=0, learning_rate=1e-3)}
    return GRPOConfig(**{**base, **overrides})


def test_early_stopping_callback_stops_the_run_when_the_metric_stops_improving(tiny_model_dir, sevens_jsonl, tmp_path):
    # Patience 2 as Trainer counts it: the evaluation before step 1 sets nothing (eval_on_start); step 1's sets best_metric 0.5;
    # steps 2 and 3 do not beat it (counter 1, 2), so the run stops after step 3, as a last step: logged, saved, final/ written.
    out = tmp_path / "run"
    run = GRPOTrainer(model=str(tiny_model_dir), reward_funcs=constant, args=early_config(out, sevens_jsonl, metric_for_best_model="reward_mean"),
                      callbacks=[EarlyStoppingCallback(early_stopping_patience=2)], log=quiet)
    summary = run.train()
    assert (summary["steps"], summary["stopped_early"]) == (3, True)
    assert (run.state.best_metric, run.state.best_global_step) == (0.5, 1)
    assert (out / "checkpoint-3").is_dir() and (out / "final").is_dir()
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == pytest.approx([2 * k / 57 for k in (1, 2, 3)])  # 64 rows, 7 held out: 2 prompts a step
    assert all(k in rows[0] for k in ("clip_ratio/low_min", "clip_ratio/high_max", "completions/max_terminated_length"))


def test_what_early_stopping_needs_is_refused_in_one_line_before_anything_is_written(tiny_model_dir, sevens_jsonl, tmp_path):
    out = tmp_path / "run"
    stop = [EarlyStoppingCallback()]
    for overrides, message in (({}, "metric_for_best_model: EarlyStoppingCallback stops when it stops improving, and it is not set; set it "
                                    "to one of eval_accuracy, eval_reward_mean, eval_rewards/constant/mean"),
                               ({"metric_for_best_model": "eval_nope"}, "'eval_nope' is not a held-out score of this run"),
                               ({"metric_for_best_model": "accuracy", "eval_strategy": "no"}, "eval_strategy: EarlyStoppingCallback needs")):
        with pytest.raises(ConfigError, match=message):
            GRPOTrainer(model=str(tiny_model_dir), reward_funcs=constant, args=early_config(out, sevens_jsonl, **overrides),
                        callbacks=stop, log=quiet)
    with pytest.raises(ConfigError, match="the run has no held-out evaluation"):
        GRPOTrainer(model=str(tiny_model_dir), reward_funcs=constant, log=quiet,
                    args=early_config(out, sevens_jsonl, metric_for_best_model="accuracy", eval_strategy="no", num_eval_prompts=None))
    assert not out.exists()
    # TrainingArguments' default: greater is better unless the name ends in loss.
    assert GRPOConfig(metric_for_best_model="eval_accuracy").greater_is_better is True
    assert GRPOConfig(metric_for_best_model="eval_loss").greater_is_better is False


# ------------------------------------------------------------------------------ reward models ----


def test_a_reward_model_without_a_chat_template_is_refused_before_anything_is_written(tiny_model_dir, tmp_path):
    tokenizer = build_tokenizer()
    tokenizer.chat_template = None
    rm = LlamaForSequenceClassification(LlamaConfig(vocab_size=len(tokenizer), hidden_size=16, intermediate_size=32, num_hidden_layers=1,
                                                    num_attention_heads=2, num_key_value_heads=2, num_labels=1,
                                                    pad_token_id=tokenizer.pad_token_id))
    rm.config._name_or_path = "org/rm"
    chat = Dataset.from_list([{"prompt": [{"role": "user", "content": f"{i}+1="}], "answer": str(i + 1)} for i in range(8)])
    out = tmp_path / "run"
    with pytest.raises(ConfigError, match="the tokenizer of reward model 'rm' has no chat template, so the conversational prompts"):
        GRPOTrainer(model=str(tiny_model_dir), reward_funcs=rm, reward_processing_classes=tokenizer, train_dataset=chat,
                    args=GRPOConfig(output_dir=str(out), num_generations=2, per_device_train_batch_size=2, max_steps=1), log=quiet)
    assert not out.exists()
