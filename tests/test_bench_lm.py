"""scripts/bench_lm.py stays runnable: its FLOP count is the hand-derived one, its options parse, and (slow,
needs the bench extra) a one-step run of both sides writes lm.json and lm.md with the documented keys."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from grpo_lm.argparsing import field_docs, parse_args
from grpo_lm.lm.tiny_model import build_model, build_tokenizer

ROOT = Path(__file__).parent.parent
sys.path.insert(0, str(ROOT / "scripts"))
import bench_lm  # noqa: E402  (a script, not a package: importable once scripts/ is on the path)


def test_flops_per_token_of_the_builtin_tiny_model_is_the_hand_count():
    # builtin:tiny: 4 layers, d_model 128, MLP 512, 4 heads of 32 (no GQA), vocab 98, embedding tied to the head.
    # Per layer: q, k, v, o = 4 * 128 * 128 = 65,536; gate, up, down = 3 * 128 * 512 = 196,608; two RMSNorms = 256.
    # 4 * 262,400 + the final norm (128) = 1,049,728 non-embedding parameters.
    model = build_model(build_tokenizer())
    n = bench_lm.non_embedding_params(model)
    assert n == 4 * (4 * 128 * 128 + 3 * 128 * 512 + 2 * 128) + 128 == 1_049_728
    # 2 * N + the output head 2 * 128 * 98 = 25,088 + attention 4 * layers * context * d = 4 * 4 * 10 * 128 = 20,480.
    assert bench_lm.flops_per_token(n, d_model=128, n_layers=4, vocab=98, context=10) == 2_099_456 + 25_088 + 20_480


def test_round_seconds_groups_optimizer_steps_into_generation_rounds():
    # Both sides log one step per optimizer update, num_iterations of them per round.
    assert bench_lm.round_seconds({"side": "trl", "step_seconds": [1.0, 2.0, 3.0, 4.0]}, num_iterations=2) == [3.0, 7.0]
    assert bench_lm.round_seconds({"side": "ours", "step_seconds": [1.0, 2.0, 3.0]}, num_iterations=1) == [1.0, 2.0, 3.0]


def test_bench_options_parse_the_project_way_and_each_is_documented():
    args = parse_args(bench_lm.BenchArgs, ["--steps", "5", "--matmul_sizes", "64,128", "--loss_type", "dapo"], "bench_lm.py", "")
    assert (args.steps, args.matmul_sizes, args.loss_type, args.batch_size) == (5, [64, 128], "dapo", 16 * 8)
    assert set(field_docs(bench_lm.BenchArgs)) == {f for f in bench_lm.BenchArgs.__dataclass_fields__}


def test_pool_lm_seeds_pairs_the_seeds_of_several_runs(tmp_path):
    import pool_lm_seeds

    assert pool_lm_seeds.sign_test_p(0, 0) == 1.0
    assert pool_lm_seeds.sign_test_p(5, 0) == pytest.approx(2 / 32)  # 2 * (1/2)^5
    assert pool_lm_seeds.sign_test_p(2, 4) == pytest.approx(2 * (1 + 6 + 15) / 64)

    def lm_json(name: str, pairs: dict[int, tuple[float, float]]) -> Path:
        runs = [{"side": side, "seed": seed, "heldout_accuracy": acc[i]} for seed, acc in pairs.items() for i, side in enumerate(("ours", "trl"))]
        (tmp_path / name).write_text(json.dumps({"runs": runs}))
        return tmp_path / name

    a, b = lm_json("a.json", {0: (0.5, 0.4), 1: (0.3, 0.4)}), lm_json("b.json", {2: (0.6, 0.5)})
    out = subprocess.run([sys.executable, "scripts/pool_lm_seeds.py", str(a), str(b)], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    assert "| 1 | 0.300 | 0.400 | -0.100 |" in out and "3 seeds. Median: ours 0.500, TRL 0.400" in out
    assert "Ours higher on 2, TRL higher on 1, ties 0; two-sided sign test p = 1.00" in out
    again = subprocess.run([sys.executable, "scripts/pool_lm_seeds.py", str(a), str(a)], cwd=ROOT, capture_output=True, text=True)
    assert again.returncode == 2 and "seed 0 of ours is already in an earlier file" in again.stderr


@pytest.mark.slow
def test_bench_lm_script_runs(tmp_path):
    """A one-round, one-repetition run of both sides plus the roofline and profile: every documented key is written."""
    pytest.importorskip("trl")
    cmd = [sys.executable, "scripts/bench_lm.py", "--steps", "1", "--repeats", "1", "--profile_steps", "1", "--generate_repeats", "1",
           "--num_eval_prompts", "20", "--matmul_sizes", "64", "--work_dir", str(tmp_path / "work"), "--out", str(tmp_path)]
    subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True)
    result = json.loads((tmp_path / "lm.json").read_text())
    for side in ("ours", "trl"):
        assert {"completions_per_s", "tokens_per_s", "peak_rss_mb", "heldout_accuracy"} <= set(result[side])
        assert result[side]["completions"] == 16 * 8
    assert result["ratio_completions_per_s"] > 0
    assert {"generation", "scoring", "logprob_recompute", "forward", "backward", "optimizer", "other"} == set(result["profile"]["phases"])
    assert result["roofline"]["flops_per_generated_token"] > 0 and result["roofline"]["raw_generate"]["tokens_per_s"] > 0
    assert {"settings", "machine", "date", "differences", "targets"} <= set(result)
    assert "| ours / TRL |" in (tmp_path / "lm.md").read_text()


@pytest.mark.slow
@pytest.mark.parametrize("loss_type", ["grpo", "dapo", "dr_grpo"])
@pytest.mark.parametrize("fast", [False, True])  # True: the trainer's default path for a Llama, fast_decoder
def test_one_update_has_trls_loss_and_gradient(tmp_path, tiny_model_dir, loss_type, fast):
    """The benchmark compares like with like: on one batch of sampled completions (left-padded prompts of different
    lengths, completions ending at EOS or clipped), our loss and every parameter's gradient equal TRL's."""
    trl = pytest.importorskip("trl")
    import torch
    from datasets import Dataset
    from transformers import AutoModelForCausalLM

    from grpo_lm.advantages import group_advantages
    from grpo_lm.lm.generation import sample
    from grpo_lm.lm.logprobs import token_logprobs
    from grpo_lm.losses import policy_loss

    tokenizer = build_tokenizer()
    ours = AutoModelForCausalLM.from_pretrained(tiny_model_dir, dtype=torch.float32)
    torch.manual_seed(0)
    g, prompts = 4, ["7+5=", "12+34=", "3+80=", "99+99="]
    rollout = sample(ours, tokenizer, [p for p in prompts for _ in range(g)], max_completion_length=6)
    assert rollout.prompt_mask.sum(dim=1).unique().numel() > 1 and rollout.clipped.any() and not rollout.clipped.all()
    advantages = group_advantages(torch.rand(len(prompts) * g), g, unbiased_std=True)

    ours.train()
    logp, _ = token_logprobs(ours, rollout.prompt_ids, rollout.prompt_mask, rollout.completion_ids, rollout.completion_mask,
                             temperature=1.0, group_size=g, fast=fast)
    loss = policy_loss(logp, logp.detach(), advantages, rollout.completion_mask, loss_type=loss_type, epsilon=0.2,
                       max_completion_length=6).loss
    loss.backward()

    config = trl.GRPOConfig(output_dir=str(tmp_path / "trl"), use_cpu=True, bf16=False, model_init_kwargs={"dtype": torch.float32},
                            per_device_train_batch_size=len(prompts) * g, num_generations=g, max_completion_length=6,
                            loss_type=loss_type, epsilon=0.2, beta=0.0, report_to="none", activation_checkpointing=False)
    trainer = trl.GRPOTrainer(model=str(tiny_model_dir), reward_funcs=lambda completions, **_: [0.0] * len(completions), args=config,
                              train_dataset=Dataset.from_list([{"prompt": p} for p in prompts]), processing_class=tokenizer)
    trainer.model.train()
    trainer.current_gradient_accumulation_steps = 1  # what TRL's training loop sets before each step (nothing accumulated)
    inputs = {"prompt_ids": rollout.prompt_ids, "prompt_mask": rollout.prompt_mask, "completion_ids": rollout.completion_ids,
              "completion_mask": rollout.completion_mask, "advantages": advantages,
              "num_items_in_batch": rollout.completion_mask.sum()}  # dapo's normaliser: the generation batch's tokens
    trl_loss = trainer.compute_loss(trainer.model, inputs)
    trl_loss.backward()

    assert float(loss) == pytest.approx(float(trl_loss), rel=1e-5, abs=1e-7)
    theirs = dict(trainer.model.named_parameters())
    for name, p in ours.named_parameters():
        assert torch.allclose(p.grad, theirs[name].grad, rtol=1e-4, atol=1e-7), name


@pytest.mark.slow
@pytest.mark.parametrize("group_size, fast", [(1, False), (4, False), (4, True)])  # (4, True): our trainer's path
def test_trls_generation_draws_our_samples_under_one_seed(tmp_path, tiny_model_dir, group_size, fast):
    """The benchmark's sampling settings give TRL's generation path and ours one distribution: seeded alike, the same tokens."""
    trl = pytest.importorskip("trl")
    import torch
    from datasets import Dataset

    from grpo_lm.lm.generation import sample
    from grpo_lm.lm.models import load_model_and_tokenizer

    model, tokenizer = load_model_and_tokenizer(str(tiny_model_dir))
    args = bench_lm.BenchArgs(num_generations=4, max_completion_length=6)
    rows = [{"prompt": p} for p in ["7+5=", "12+34=", "3+80="]]
    trainer = trl.GRPOTrainer(model=str(tiny_model_dir), reward_funcs=lambda completions, **_: [0.0] * len(completions),
                              args=bench_lm.trl_config(args, 0, tmp_path / "trl"), train_dataset=Dataset.from_list(rows),
                              processing_class=tokenizer)
    prompts = [r["prompt"] for r in rows for _ in range(4)]
    for seed in range(3):
        torch.manual_seed(seed)
        ours = sample(model, tokenizer, prompts, max_completion_length=6, group_size=group_size, fast=fast)
        torch.manual_seed(seed)
        prompt_ids, _, fields = trainer._tokenize_prompts(prompts)
        theirs = trainer._generate_single_turn(prompt_ids, None, fields, 4)[0]  # (completion ids, logprobs, sampling mask) in TRL 1.20
        assert ours.completion_id_lists() == theirs, seed


CHATS = [
    [{"role": "user", "content": "What is 7+5?"}],
    [{"role": "system", "content": "You add numbers."}, {"role": "user", "content": "What is 12+34?"}],
    [{"role": "user", "content": "3+80"}],
    [{"role": "system", "content": "Answer with a number only, please."}, {"role": "user", "content": "What is 99+99? Think it over."}],
]
"""Conversational prompts of four different rendered lengths (with and without a system message) for the Qwen2 chat model."""


@pytest.mark.slow
@pytest.mark.parametrize("chat_template_kwargs", [None, {"enable_thinking": False}])  # the ChatML template ignores enable_thinking
def test_conversational_prompts_have_trls_prompt_ids(tmp_path, tiny_chat_model_dir, chat_template_kwargs):
    """Both sides put the same tokens before a conversational completion: for conversations with and without a system
    message, multi-turn, non-ASCII and of different lengths, ``render_prompts`` then the tokenizer without special tokens gives
    exactly the ids of TRL's ``_tokenize_prompts`` (its ``apply_chat_template(tokenize=True)``), for the messages as given and
    as read back from the training dataset, and ``sample``'s Rollout holds those ids, left-padded, row for row (one per
    prompt and in groups of 4)."""
    trl = pytest.importorskip("trl")
    import torch
    from datasets import Dataset

    from grpo_lm.lm.chat import render_prompts
    from grpo_lm.lm.generation import sample
    from grpo_lm.lm.models import load_model_and_tokenizer

    model, tokenizer = load_model_and_tokenizer(str(tiny_chat_model_dir))
    chats = [*CHATS, [{"role": "user", "content": "What is 1+1?"}, {"role": "assistant", "content": "2"}, {"role": "user", "content": "And 2+2?"}],
             [{"role": "user", "content": "Wie viel ist 3+4? Grüße"}]]
    texts = render_prompts(tokenizer, chats, chat_template_kwargs)
    assert texts == render_prompts(tokenizer, chats) and all(t.endswith("<|im_end|>\n<|im_start|>assistant\n") for t in texts)
    ours = [tokenizer(t, add_special_tokens=False)["input_ids"] for t in texts]
    assert len({len(ids) for ids in ours}) == len(chats)  # every length differs: left padding is exercised

    config = trl.GRPOConfig(output_dir=str(tmp_path / "trl"), use_cpu=True, bf16=False, model_init_kwargs={"dtype": torch.float32},
                            per_device_train_batch_size=4, num_generations=4, max_completion_length=2, chat_template_kwargs=chat_template_kwargs,
                            report_to="none", activation_checkpointing=False)
    trainer = trl.GRPOTrainer(model=str(tiny_chat_model_dir), reward_funcs=lambda completions, **_: [0.0] * len(completions), args=config,
                              train_dataset=Dataset.from_list([{"prompt": c} for c in chats]), processing_class=tokenizer)
    theirs, images, fields = trainer._tokenize_prompts(chats)
    assert [list(ids) for ids in theirs] == ours and images is None and fields == {}
    from_rows, _, _ = trainer._tokenize_prompts([row["prompt"] for row in trainer.train_dataset])  # after the Arrow round trip
    assert [list(ids) for ids in from_rows] == ours

    for g in (1, 4):
        rollout = sample(model, tokenizer, [c for c in chats for _ in range(g)], max_completion_length=2,
                         chat_template_kwargs=chat_template_kwargs, group_size=g, fast=False)
        mask = rollout.prompt_mask.bool()
        assert [ids[m].tolist() for ids, m in zip(rollout.prompt_ids, mask)] == [ids for ids in ours for _ in range(g)], g
        assert torch.equal(mask, mask.cummax(dim=1).values), g  # left-padded: each row's ones are a suffix
        assert bool((rollout.prompt_ids[~mask] == tokenizer.pad_token_id).all()), g


@pytest.mark.slow
@pytest.mark.parametrize("loss_type", ["grpo", "dapo"])
@pytest.mark.parametrize("stale", [False, True])  # True: old log-probs off the current ones, as in a later iteration on the batch
@pytest.mark.parametrize("fast", [False, True])  # True: the trainer's default path for a Qwen2, fast_decoder
def test_one_conversational_update_has_trls_loss_and_gradient(tmp_path, tiny_chat_model_dir, loss_type, stale, fast):
    """On conversational prompts the benchmark still compares like with like: for a batch that our ``sample`` draws from the
    Qwen2 chat model (4 chat-templated prompts of different rendered lengths, so left-padded, in groups of 4; completions
    ended by the template's EOS ``<|im_end|>`` or clipped), our loss, with each group's prompt run once, and every
    parameter's gradient equal those of TRL's ``compute_loss`` (a GRPOTrainer built on the conversational dataset) on the
    same inputs; with stale old log-probs (ratios off 1, some clipped) too, so the clipped objective is compared as well."""
    trl = pytest.importorskip("trl")
    import torch
    from datasets import Dataset
    from transformers import AutoModelForCausalLM, AutoTokenizer

    from grpo_lm.advantages import group_advantages
    from grpo_lm.lm.generation import sample
    from grpo_lm.lm.logprobs import token_logprobs
    from grpo_lm.losses import policy_loss

    tokenizer = AutoTokenizer.from_pretrained(tiny_chat_model_dir)
    ours = AutoModelForCausalLM.from_pretrained(tiny_chat_model_dir, dtype=torch.float32)
    torch.manual_seed(3)  # a seed under which the untrained model ends a completion with EOS (p ~ 1/300 a token)
    g, n = 4, 6
    rollout = sample(ours, tokenizer, [c for c in CHATS for _ in range(g)], max_completion_length=n, group_size=g, fast=False)
    assert rollout.prompt_mask.sum(dim=1).unique().numel() == len(CHATS) and rollout.clipped.any() and not rollout.clipped.all()
    ended = ~rollout.clipped
    assert bool((rollout.completion_ids[ended, rollout.lengths[ended] - 1] == tokenizer.eos_token_id).all())
    advantages = group_advantages(torch.rand(len(CHATS) * g), g, unbiased_std=True)

    ours.train()
    logp, _ = token_logprobs(ours, rollout.prompt_ids, rollout.prompt_mask, rollout.completion_ids, rollout.completion_mask,
                             temperature=1.0, group_size=g, fast=fast)
    old_logp = logp.detach()
    if stale:
        old_logp = old_logp + 0.3 * torch.randn(old_logp.shape, generator=torch.Generator().manual_seed(0))
        ratio = (logp.detach() - old_logp).exp()[rollout.completion_mask.bool()]
        assert bool(((ratio < 0.8) | (ratio > 1.2)).any() and ((ratio > 0.8) & (ratio < 1.2)).any())  # clipped and unclipped tokens
    loss = policy_loss(logp, old_logp, advantages, rollout.completion_mask, loss_type=loss_type, epsilon=0.2, max_completion_length=n).loss
    loss.backward()

    config = trl.GRPOConfig(output_dir=str(tmp_path / "trl"), use_cpu=True, bf16=False, model_init_kwargs={"dtype": torch.float32},
                            per_device_train_batch_size=len(CHATS) * g, num_generations=g, max_completion_length=n,
                            loss_type=loss_type, epsilon=0.2, beta=0.0, report_to="none", activation_checkpointing=False)
    trainer = trl.GRPOTrainer(model=str(tiny_chat_model_dir), reward_funcs=lambda completions, **_: [0.0] * len(completions), args=config,
                              train_dataset=Dataset.from_list([{"prompt": c} for c in CHATS]), processing_class=tokenizer)
    assert trainer.eos_token_ids == [tokenizer.eos_token_id]  # the template's end of turn is the tokenizer's EOS: one stop token
    trainer.model.train()
    trainer.current_gradient_accumulation_steps = 1  # what TRL's training loop sets before each step (nothing accumulated)
    inputs = {"prompt_ids": rollout.prompt_ids, "prompt_mask": rollout.prompt_mask, "completion_ids": rollout.completion_ids,
              "completion_mask": rollout.completion_mask, "advantages": advantages,
              "num_items_in_batch": rollout.completion_mask.sum()}  # dapo's normaliser: the generation batch's tokens
    if stale:
        inputs["old_per_token_logps"] = old_logp  # without it TRL takes its own log-probs, detached (num_iterations 1)
    trl_loss = trainer.compute_loss(trainer.model, inputs)
    trl_loss.backward()

    assert float(loss.detach()) == pytest.approx(float(trl_loss.detach()), rel=1e-5, abs=1e-7)
    theirs = dict(trainer.model.named_parameters())
    assert set(theirs) == {name for name, _ in ours.named_parameters()}
    for name, p in ours.named_parameters():
        assert torch.allclose(p.grad, theirs[name].grad, rtol=1e-4, atol=1e-7), name


@pytest.mark.slow
@pytest.mark.parametrize("group_size, fast", [(1, False), (4, False), (4, True)])  # (4, True): our trainer's path
def test_trls_generation_draws_our_conversational_samples_under_one_seed(tmp_path, tiny_chat_model_dir, group_size, fast):
    """On conversational prompts the benchmark's sampling settings give TRL's generation path and ours one distribution:
    seeded alike, our ``sample`` (chat template rendered by us, ``model.generate``, each group's prompt prefilled once when
    G = 4) and TRL's ``_tokenize_prompts`` + ``_generate_single_turn`` draw the same tokens from the Qwen2 chat model,
    stopping at the same EOS."""
    trl = pytest.importorskip("trl")
    import torch
    from datasets import Dataset

    from grpo_lm.lm.generation import sample
    from grpo_lm.lm.models import load_model_and_tokenizer

    model, tokenizer = load_model_and_tokenizer(str(tiny_chat_model_dir))
    args = bench_lm.BenchArgs(num_generations=4, max_completion_length=12)
    rows = [{"prompt": c} for c in CHATS[:3]]
    trainer = trl.GRPOTrainer(model=str(tiny_chat_model_dir), reward_funcs=lambda completions, **_: [0.0] * len(completions),
                              args=bench_lm.trl_config(args, 0, tmp_path / "trl"), train_dataset=Dataset.from_list(rows),
                              processing_class=tokenizer)
    prompts = [r["prompt"] for r in rows for _ in range(4)]
    ended = 0
    for seed in range(3):
        torch.manual_seed(seed)
        ours = sample(model, tokenizer, prompts, max_completion_length=12, group_size=group_size, fast=fast)
        torch.manual_seed(seed)
        prompt_ids, _, fields = trainer._tokenize_prompts(prompts)
        theirs = trainer._generate_single_turn(prompt_ids, None, fields, 4)[0]  # TRL 1.20: (completion_ids, logprobs, sampling_mask)
        assert ours.completion_id_lists() == theirs, seed
        ended += int((~ours.clipped).sum())
    assert ended > 0  # some completion stopped at EOS, on both sides alike


def test_the_scale_ladders_tokenizers_have_the_shapes_vocabulary_and_end_completions():
    """bench_lm_scale's BPE, trained here and topped up with added tokens, has exactly the vocabulary asked for, an EOS and a pad."""
    import bench_lm_scale

    tokenizer = bench_lm_scale.bpe_tokenizer(3000)
    assert len(tokenizer) == 3000 and tokenizer.eos_token == "<eos>" and tokenizer.pad_token == "<pad>"
    ids = tokenizer("abc def ->", add_special_tokens=False)["input_ids"]
    assert tokenizer.decode(ids) == "abc def ->"
    assert [s.name for s in bench_lm_scale.SIZES] == ["builtin-1m", "llama-25m", "smollm2-135m", "qwen2.5-0.5b-6-layers"]
    assert [s.pairs for s in bench_lm_scale.SIZES] == [5, 3, 2, 2]  # the pairs the issue asks for at each size


@pytest.mark.slow
def test_bench_lm_scale_script_runs(tmp_path):
    """One pair of two-step runs on the built-in shape: lm_scale.json has the documented keys, the .md its table, the plot exists."""
    pytest.importorskip("trl")
    cmd = [sys.executable, "scripts/bench_lm_scale.py", "--sizes", "builtin-1m", "--pairs", "1", "--steps", "2", "--out", str(tmp_path),
           "--work_dir", str(tmp_path / "work")]
    subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True)
    result = json.loads((tmp_path / "lm_scale.json").read_text())
    assert result["trl_version"] and len(result["sizes"]) == 1
    size = result["sizes"][0]
    assert {"name", "params", "vocab", "ratio_completions_per_s", "ratio_peak_rss_mb", "pairs"} <= set(size)
    assert size["pairs"][0]["ours"]["forward"] == "fast_decoder" and size["ratio_completions_per_s"] > 0
    assert "| builtin-1m |" in (tmp_path / "lm_scale.md").read_text() and (tmp_path / "lm_scale.png").is_file()
