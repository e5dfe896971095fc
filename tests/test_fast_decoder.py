"""fast_decoder computes what transformers' Llama, Mistral, Qwen2 and Qwen3 compute (log-probs, gradients, samples) and refuses what it
does not cover."""

import json

import pytest
import torch
from peft import LoraConfig, get_peft_model
from support import OLD_DEFAULTS, assert_same_scores, largest_saved, scores_and_grads
from transformers import (
    AutoModelForCausalLM,
    AutoTokenizer,
    GPT2Config,
    GPT2LMHeadModel,
    LlamaConfig,
    LlamaForCausalLM,
    MistralConfig,
    MistralForCausalLM,
    PreTrainedModel,
    Qwen2Config,
    Qwen2ForCausalLM,
    Qwen3Config,
    Qwen3ForCausalLM,
)

from grpo_lm.config import GRPOConfig
from grpo_lm.lm import fast_kernels, fast_weights
from grpo_lm.lm.generation import generate_keywords, sample
from grpo_lm.lm.logprobs import token_logprobs
from grpo_lm.lm.tiny_model import build_tokenizer
from grpo_lm.lm.trainer import GRPOTrainer

PROMPTS = [p for p in ["1+1=", "12+34=", "7+5="] for _ in range(4)]  # 3 groups of G = 4, left-padded to different widths


def gqa_llama(**overrides) -> LlamaForCausalLM:
    """Grouped-query attention (4 query heads on 2 kv heads), an untied head and llama3 rope scaling: the paths the built-in model skips."""
    tok = build_tokenizer()
    rope = {"rope_type": "llama3", "rope_theta": 500000.0, "factor": 8.0, "low_freq_factor": 1.0, "high_freq_factor": 4.0,
            "original_max_position_embeddings": 16}
    config = dict(vocab_size=len(tok), hidden_size=64, intermediate_size=96, num_hidden_layers=2, num_attention_heads=4,
                  num_key_value_heads=2, max_position_embeddings=64, tie_word_embeddings=False, rope_parameters=rope,
                  pad_token_id=tok.pad_token_id, eos_token_id=tok.eos_token_id, bos_token_id=None)
    config.update(overrides)
    torch.manual_seed(1)
    return LlamaForCausalLM(LlamaConfig(**config)).eval()


def decoder(config_class: type, model_class: type, **overrides) -> PreTrainedModel:
    """A tiny decoder of another family on the built-in tokenizer, grouped-query, with every bias and norm weight drawn at random:
    transformers initialises biases to 0 and norms to 1, which would hide a bias or norm weight put in the wrong row."""
    tok = build_tokenizer()
    config = dict(vocab_size=len(tok), hidden_size=64, intermediate_size=96, num_hidden_layers=2, num_attention_heads=4,
                  num_key_value_heads=2, max_position_embeddings=64, pad_token_id=tok.pad_token_id, eos_token_id=tok.eos_token_id,
                  bos_token_id=None)
    config.update(overrides)
    torch.manual_seed(2)
    model = model_class(config_class(**config))
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("bias"):
                p.normal_(std=0.3)
            elif "norm" in name:
                p.normal_(mean=1.0, std=0.3)
    return model.eval()


ARCHITECTURES = {
    "builtin": None,
    "gqa": gqa_llama,
    "llama_biases": lambda: decoder(LlamaConfig, LlamaForCausalLM, attention_bias=True, mlp_bias=True),
    "mistral": lambda: decoder(MistralConfig, MistralForCausalLM, sliding_window=None, tie_word_embeddings=False),
    "qwen2": lambda: decoder(Qwen2Config, Qwen2ForCausalLM, tie_word_embeddings=True),  # biases on q, k and v
    "qwen3": lambda: decoder(Qwen3Config, Qwen3ForCausalLM, head_dim=32, tie_word_embeddings=True),  # q/k norms; 4 x 32 != 64
}


@pytest.fixture(params=list(ARCHITECTURES))
def model_and_tokenizer(request, tiny_model_dir):
    tok = AutoTokenizer.from_pretrained(tiny_model_dir)
    model = AutoModelForCausalLM.from_pretrained(tiny_model_dir) if request.param == "builtin" else ARCHITECTURES[request.param]()
    assert fast_weights.unsupported_reason(model) is None
    return model.eval(), tok


@pytest.mark.parametrize("length", [1, 6])  # 1: the scoring pass has no completion token as input at all
@pytest.mark.parametrize("group_size", [1, 4])
def test_log_probs_entropies_and_gradients_are_transformers(model_and_tokenizer, group_size, length):
    model, tok = model_and_tokenizer
    torch.manual_seed(0)
    r = sample(model, tok, PROMPTS, max_completion_length=length)
    ref = scores_and_grads(model, r, group_size=group_size)
    assert_same_scores(ref, scores_and_grads(model, r, group_size=group_size, fast=True), r.completion_mask)
    ref_grads = ref[2]
    assert all(float(g.abs().max()) > 0 for g in ref_grads.values())  # every parameter is reached, q/k/v and gate/up included


@pytest.mark.parametrize("sampling", [{}, {"temperature": 0.7, "top_k": 5, "top_p": 0.9}, {"greedy": True}, {"min_new_tokens": 6},
                                      {"min_new_tokens": 3, "greedy": True}])
@pytest.mark.parametrize("group_size", [1, 4])
def test_decode_draws_generates_tokens_under_one_seed(model_and_tokenizer, sampling, group_size):
    model, tok = model_and_tokenizer
    for seed in range(3):
        torch.manual_seed(seed)
        ref = sample(model, tok, PROMPTS, max_completion_length=6, group_size=group_size, **sampling)
        torch.manual_seed(seed)
        ours = sample(model, tok, PROMPTS, max_completion_length=6, group_size=group_size, fast=True, **sampling)
        assert ours.completion_id_lists() == ref.completion_id_lists() and ours.texts == ref.texts
        # The same width too: both stop once every row has its EOS, and pad the finished rows.
        assert torch.equal(ours.completion_ids, ref.completion_ids) and torch.equal(ours.clipped, ref.clipped)


def test_bfloat16_runs_and_agrees_to_bfloat16_rounding(tiny_model_dir):
    """The dtype casts around the complex rotary and the float32 softmax: a bf16 model samples the same texts and scores within bf16 error."""
    tok = AutoTokenizer.from_pretrained(tiny_model_dir)
    model = AutoModelForCausalLM.from_pretrained(tiny_model_dir, dtype=torch.bfloat16).eval()
    torch.manual_seed(0)
    ref = sample(model, tok, PROMPTS, max_completion_length=6, group_size=4)
    torch.manual_seed(0)
    assert sample(model, tok, PROMPTS, max_completion_length=6, group_size=4, fast=True).texts == ref.texts
    args = (ref.prompt_ids, ref.prompt_mask, ref.completion_ids, ref.completion_mask)
    theirs, ours = (token_logprobs(model, *args, group_size=4, fast=fast)[0] for fast in (False, True))
    assert ours.dtype == torch.float32 and torch.allclose(ours[ref.completion_mask.bool()], theirs[ref.completion_mask.bool()], atol=0.1)


@pytest.mark.parametrize("make, reason", [
    (lambda: decoder(MistralConfig, MistralForCausalLM, sliding_window=16), "sliding attention window"),
    (lambda: decoder(Qwen2Config, Qwen2ForCausalLM, use_sliding_window=True, sliding_window=16, max_window_layers=1), "sliding attention window"),
    (lambda: gqa_llama(attention_dropout=0.1), "attention_dropout"),
    (lambda: gqa_llama(rope_parameters={"rope_type": "dynamic", "rope_theta": 10000.0, "factor": 2.0}), "rope type 'dynamic'"),
    (lambda: GPT2LMHeadModel(GPT2Config(n_layer=1, n_embd=32, n_head=2, vocab_size=98)), "GPT2LMHeadModel"),
])
def test_what_it_does_not_cover_is_named(make, reason):
    assert reason in fast_weights.unsupported_reason(make())


def test_a_generation_config_that_only_generate_applies_sends_sampling_to_generate():
    """The check is sampling's alone (scoring never reads the generation config), and a field that the rollout's own keywords
    override, as TRL's explicit repetition_penalty 1.0 overrides Qwen2.5-Instruct's 1.05, keeps sampling on fast_decoder."""
    model = gqa_llama()
    keywords = generate_keywords(greedy=False)
    model.generation_config.repetition_penalty = 1.3
    assert fast_weights.unsupported_reason(model) is None and fast_weights.generation_reason(model.generation_config, keywords) is None
    model.generation_config.no_repeat_ngram_size = 2
    assert "generation_config.no_repeat_ngram_size = 2" in fast_weights.generation_reason(model.generation_config, keywords)
    assert fast_weights.generation_reason(model.generation_config, {**keywords, "no_repeat_ngram_size": 0}) is None  # overridden: plain
    assert "generation_kwargs suppress_tokens = [5]" in fast_weights.generation_reason(None, {**keywords, "suppress_tokens": [5]})
    with pytest.raises(ValueError, match="fast sampling cannot apply generation_config.no_repeat_ngram_size"):
        sample(model, build_tokenizer(), PROMPTS, max_completion_length=2, fast=True)


@pytest.mark.parametrize("sampling", [{"repetition_penalty": 2.0, "temperature": 0.3}, {"repetition_penalty": 0.5, "temperature": 0.5, "top_k": 8},
                                      {"min_p": 0.3, "temperature": 0.3}, {"min_p": 0.1, "top_p": 0.9, "repetition_penalty": 1.3, "temperature": 0.5},
                                      {"repetition_penalty": 3.0, "greedy": True}, {"checkpoint_min_p": 0.3, "temperature": 0.3}])
@pytest.mark.parametrize("group_size", [1, 4])
def test_decode_applies_repetition_penalty_and_min_p_as_generate(model_and_tokenizer, sampling, group_size):
    """TRL's repetition_penalty and min_p on fast_decoder: generate's tokens under one seed, and not the tokens drawn without them
    (so neither side ignores them). A checkpoint's own min_p, which TRL's unset min_p leaves in force, is applied on both sides.
    A low temperature sharpens the test models' near-uniform distributions, which leave min_p nothing to cut and the penalty
    little to change."""
    model, tok = model_and_tokenizer
    sampling = dict(sampling)
    checkpoint_min_p = sampling.pop("checkpoint_min_p", None)
    plain = {k: v for k, v in sampling.items() if k not in ("repetition_penalty", "min_p")}
    changed = False
    for seed in range(3):
        model.generation_config.min_p = checkpoint_min_p
        torch.manual_seed(seed)
        ref = sample(model, tok, PROMPTS, max_completion_length=8, group_size=group_size, **sampling)
        torch.manual_seed(seed)
        ours = sample(model, tok, PROMPTS, max_completion_length=8, group_size=group_size, fast=True, **sampling)
        assert torch.equal(ours.completion_ids, ref.completion_ids) and torch.equal(ours.clipped, ref.clipped)
        model.generation_config.min_p = None
        torch.manual_seed(seed)
        without = sample(model, tok, PROMPTS, max_completion_length=8, group_size=group_size, **plain).completion_ids
        changed |= without.shape != ref.completion_ids.shape or not torch.equal(without, ref.completion_ids)
    assert changed


def test_decode_stops_at_every_eos_id_as_generate(model_and_tokenizer):
    """A generation_config that lists two EOS ids (an end-of-turn token beside the EOS): each ends a completion, in generate and
    in decode alike, and the completion mask ends at the first of either."""
    model, tok = model_and_tokenizer
    torch.manual_seed(0)
    drawn = sample(model, tok, PROMPTS, max_completion_length=8).completion_ids[:, 1:].flatten().tolist()
    second = max(set(drawn) - {tok.eos_token_id, tok.pad_token_id}, key=drawn.count)  # a token the model draws often
    model.generation_config.eos_token_id = [tok.eos_token_id, second]
    ended_at_second = 0
    for seed in range(3):
        torch.manual_seed(seed)
        ref = sample(model, tok, PROMPTS, max_completion_length=8, group_size=4)
        torch.manual_seed(seed)
        ours = sample(model, tok, PROMPTS, max_completion_length=8, group_size=4, fast=True)
        assert torch.equal(ours.completion_ids, ref.completion_ids) and torch.equal(ours.clipped, ref.clipped)
        for ids, n, clipped in zip(ref.completion_ids.tolist(), ref.lengths.tolist(), ref.clipped.tolist()):
            assert not set(ids[:n - 1]) & {tok.eos_token_id, second}  # nothing before the last kept token ends it
            assert clipped == (ids[n - 1] not in (tok.eos_token_id, second))
            ended_at_second += ids[n - 1] == second
    assert ended_at_second


LORA_TARGETS = ["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"]


def with_lora(model: PreTrainedModel, **overrides):
    """``model`` under a LoRA adapter on all seven projections, B drawn at random (peft starts it at 0, which would hide a wrong B A)."""
    torch.manual_seed(3)
    config = dict(r=4, lora_alpha=8, lora_dropout=0.0, target_modules=LORA_TARGETS, init_lora_weights=False)
    return get_peft_model(model, LoraConfig(**{**config, **overrides}))


def adapter_scores(model, r, **kwargs):
    """A rollout's log-probs and entropies, and the gradient of their masked sum on each trainable (adapter) parameter."""
    model.zero_grad()
    logp, entropy = token_logprobs(model, r.prompt_ids, r.prompt_mask, r.completion_ids, r.completion_mask, temperature=0.7,
                                   with_entropy=True, **kwargs)
    (logp * r.completion_mask).sum().backward()
    return logp.detach(), entropy, {n: p.grad.clone() for n, p in model.named_parameters() if p.requires_grad}


@pytest.mark.parametrize("arch, targets", [("gqa", LORA_TARGETS), ("qwen2", LORA_TARGETS), ("qwen3", LORA_TARGETS),
                                           ("gqa", ["k_proj", "o_proj", "up_proj", "down_proj"])])  # some of a fused projection's parts only
@pytest.mark.parametrize("group_size", [1, 4])
def test_a_lora_adapter_scores_samples_and_takes_gradients_as_peft(arch, targets, group_size):
    """Under a LoRA adapter (dropout 0) the fast path is peft's forward: the same log-probs, the same gradient on every A and B
    (unmerged under autograd, down_proj merged), and the same draws under one seed (merged); with the adapter disabled (the
    reference under use_peft) it is the base model again."""
    peft_model = with_lora(ARCHITECTURES[arch](), target_modules=targets)
    tok = build_tokenizer()
    assert fast_weights.unsupported_reason(peft_model) is None
    torch.manual_seed(0)
    r = sample(peft_model, tok, PROMPTS, max_completion_length=6)
    ref = adapter_scores(peft_model, r, group_size=group_size)
    assert ref[2] and all(n.endswith(("lora_A.default.weight", "lora_B.default.weight")) for n in ref[2])
    assert all(float(g.abs().max()) > 0 for g in ref[2].values())  # every A and B of every projection is reached
    logp, entropy, grads = adapter_scores(peft_model, r, group_size=group_size, fast=True)
    m = r.completion_mask.bool()
    assert torch.allclose(logp[m], ref[0][m], atol=1e-5) and torch.allclose(entropy[m], ref[1][m], atol=1e-5)
    for name, grad in ref[2].items():
        # W + s B A and peft's W x + s B (A x) sum in different orders: A's gradient passes through a dense [out, in] one here,
        # so its rounding is relative to the tensor's scale (|grad| up to ~20), not to each element.
        assert float((grads[name] - grad).abs().max()) <= 5e-5 * float(grad.abs().max()), name
    for seed in range(2):
        torch.manual_seed(seed)
        plain = sample(peft_model, tok, PROMPTS, max_completion_length=6, group_size=group_size)
        torch.manual_seed(seed)
        fast = sample(peft_model, tok, PROMPTS, max_completion_length=6, group_size=group_size, fast=True)
        assert torch.equal(fast.completion_ids, plain.completion_ids)
    with torch.no_grad(), peft_model.disable_adapter():
        base = token_logprobs(peft_model, r.prompt_ids, r.prompt_mask, r.completion_ids, r.completion_mask, fast=True)[0]
        expected = token_logprobs(peft_model.get_base_model(), r.prompt_ids, r.prompt_mask, r.completion_ids, r.completion_mask)[0]
    assert torch.allclose(base[m], expected[m], atol=1e-5)
    adapted = token_logprobs(peft_model, r.prompt_ids, r.prompt_mask, r.completion_ids, r.completion_mask, fast=True)[0].detach()
    assert not torch.allclose(base[m], adapted[m], atol=1e-3)  # the adapter does change the model: the check above can fail


@pytest.mark.parametrize("overrides, reason", [
    ({"lora_dropout": 0.05}, "lora_dropout 0.05"),
    ({"use_dora": True}, "DoRA"),
    ({"target_modules": ["q_proj", "lm_head"]}, "output head"),
])
def test_an_adapter_the_fast_path_does_not_cover_is_named(overrides, reason):
    assert reason in fast_weights.unsupported_reason(with_lora(gqa_llama(), **overrides))


def kept_in(lines: list[str]):
    """A trainer log function that keeps each line in ``lines``."""
    return lambda *args, **_: lines.append(" ".join(map(str, args)))


@pytest.fixture(scope="module")
def qwen3_dir(tmp_path_factory):
    """The tiny Qwen3 of ARCHITECTURES with the built-in tokenizer, saved like a hub checkpoint."""
    path = tmp_path_factory.mktemp("qwen3")
    ARCHITECTURES["qwen3"]().save_pretrained(path)
    build_tokenizer().save_pretrained(path)
    return path


def token_sum_mod_7(completion_ids, **kwargs):
    """A reward that differs within almost every group, even for an untrained model, so every step updates."""
    return [float(sum(ids) % 7) for ids in completion_ids]


@pytest.mark.parametrize("which", ["builtin", "qwen2_chat", "qwen3"])
def test_the_trainer_takes_the_fast_path_and_learns_the_same(which, request, sevens_jsonl, tmp_path):
    """Seeded alike, the fast and the transformers paths sample the same tokens and take the same updates (to float rounding),
    on the built-in Llama, a Qwen2 chat model and a Qwen3; the log names the fast path."""
    model_dir = request.getfixturevalue({"builtin": "tiny_model_dir", "qwen2_chat": "tiny_chat_model_dir", "qwen3": "qwen3_dir"}[which])
    runs = []
    for fast in (True, False):
        lines: list[str] = []
        cfg = GRPOConfig(**{**OLD_DEFAULTS, **dict(
                model_name_or_path=str(model_dir), dataset_name=str(sevens_jsonl), output_dir=str(tmp_path / str(fast)),
                         num_generations=4, prompts_per_step=4, max_completion_length=4, max_steps=3,
                         num_eval_prompts=4, eval_strategy="no", save_steps=0, learning_rate=3e-3, warmup_steps=0, seed=0, fast_decoder=fast)})
        GRPOTrainer(reward_funcs=token_sum_mod_7, args=cfg, log=kept_in(lines)).train()
        runs.append([json.loads(row) for row in (tmp_path / str(fast) / "metrics.jsonl").read_text().splitlines()])
        assert ("forward: grpo_lm fast_decoder" if fast else "forward: the model's own (fast_decoder is off)") in lines
    fast_rows, plain_rows = runs
    assert [r["reward"] for r in fast_rows] == [r["reward"] for r in plain_rows]
    assert [r["completions/mean_length"] for r in fast_rows] == [r["completions/mean_length"] for r in plain_rows]
    assert [r["loss"] for r in fast_rows] == pytest.approx([r["loss"] for r in plain_rows], abs=1e-5)
    # The first update is the same to 1e-4. After it, rounding differences compound: AdamW turns a gradient element that is
    # rounding noise on one path into a step of ~learning_rate, so by the third step the norms differ by up to 0.7 % (Qwen3).
    assert fast_rows[0]["grad_norm"] == pytest.approx(plain_rows[0]["grad_norm"], rel=1e-4)
    assert [r["grad_norm"] for r in fast_rows] == pytest.approx([r["grad_norm"] for r in plain_rows], rel=2e-2)
    assert all(r["grad_norm"] > 0 for r in fast_rows)  # the rewards differ within groups: real updates


def lora_run(model_dir, data, out, **options) -> tuple[list[str], list[dict]]:
    """Two steps of a LoRA run on the tiny model; its log lines and metric rows."""
    lines: list[str] = []
    cfg = GRPOConfig(**{**OLD_DEFAULTS, **dict(
                     model_name_or_path=str(model_dir), dataset_name=str(data), output_dir=str(out), num_generations=4, prompts_per_step=4,
                     max_completion_length=4, max_steps=2, num_eval_prompts=2, eval_strategy="no", save_steps=0, use_peft=True,
                     lora_r=4, learning_rate=3e-3, warmup_steps=0, seed=0), **options})
    GRPOTrainer(reward_funcs=token_sum_mod_7, args=cfg, log=kept_in(lines)).train()
    return lines, [json.loads(row) for row in (out / "metrics.jsonl").read_text().splitlines()]


def test_the_trainer_takes_the_fast_path_under_lora_and_learns_the_same(tiny_model_dir, sevens_jsonl, tmp_path):
    """use_peft with lora_dropout 0 runs on fast_decoder and takes the updates of the model's own forward; with dropout it falls back
    and says why."""
    fast_lines, fast_rows = lora_run(tiny_model_dir, sevens_jsonl, tmp_path / "fast", lora_dropout=0.0)
    _, plain_rows = lora_run(tiny_model_dir, sevens_jsonl, tmp_path / "plain", lora_dropout=0.0, fast_decoder=False)
    assert "forward: grpo_lm fast_decoder" in fast_lines
    assert [r["reward"] for r in fast_rows] == [r["reward"] for r in plain_rows]
    assert [r["loss"] for r in fast_rows] == pytest.approx([r["loss"] for r in plain_rows], abs=1e-5)
    assert [r["grad_norm"] for r in fast_rows] == pytest.approx([r["grad_norm"] for r in plain_rows], rel=1e-3)
    assert all(r["grad_norm"] > 0 for r in fast_rows)
    lines, _ = lora_run(tiny_model_dir, sevens_jsonl, tmp_path / "dropout", max_steps=1)  # lora_dropout's default, 0.05
    assert "forward: the model's own (lora_dropout 0.05 (the fast forward has no dropout; lora_dropout 0 runs here))" in lines


@pytest.mark.parametrize("chunk_size", [1, 4])
@pytest.mark.parametrize("group_size", [1, 4])
def test_chunked_scoring_on_the_fast_path_is_the_unchunked(model_and_tokenizer, chunk_size, group_size):
    """The head and log-softmax applied a few positions at a time, recomputed in the backward: the same log-probs, entropies
    and gradients as one [B, T, V] pass, prompts shared or not."""
    model, tok = model_and_tokenizer
    torch.manual_seed(0)
    r = sample(model, tok, PROMPTS, max_completion_length=6)
    whole = scores_and_grads(model, r, group_size=group_size, fast=True, chunk_size=0)
    assert_same_scores(whole, scores_and_grads(model, r, group_size=group_size, fast=True, chunk_size=chunk_size), r.completion_mask)


@pytest.mark.parametrize("fast", [True, False])
def test_scoring_chunks_by_itself_past_the_logits_budget(fast):
    """A 50,000-token vocabulary and 16 x 24 completion tokens make 77 MB of float32 logits, past the 64 MiB budget: the default
    (chunk_size None) then keeps no vocabulary-sized tensor for the backward, and gives the unchunked values and gradients."""
    from grpo_lm.lm.logprobs import LOGITS_BUDGET_BYTES, auto_chunk_size

    vocab, b, t = 50_000, 16, 24
    assert b * t * vocab * 4 > LOGITS_BUDGET_BYTES and auto_chunk_size(b, t, vocab) == 20
    model = decoder(LlamaConfig, LlamaForCausalLM, vocab_size=vocab, hidden_size=16, intermediate_size=32, num_hidden_layers=1,
                    num_attention_heads=2, num_key_value_heads=1, tie_word_embeddings=False)
    g = torch.Generator().manual_seed(0)
    prompt_ids, completion_ids = torch.randint(3, vocab, (b, 5), generator=g), torch.randint(3, vocab, (b, t), generator=g)
    prompt_mask, completion_mask = torch.ones_like(prompt_ids), torch.ones_like(completion_ids)
    completion_mask[::2, -5:] = 0

    def run(chunk_size):
        model.zero_grad()
        with largest_saved(vocab) as saved:
            logp, _ = token_logprobs(model, prompt_ids, prompt_mask, completion_ids, completion_mask, chunk_size=chunk_size, fast=fast)
        (logp * completion_mask).sum().backward()
        return logp.detach(), {n: p.grad.clone() for n, p in model.named_parameters()}, max(saved)

    logp, grads, largest = run(None)
    plain_logp, plain_grads, plain_largest = run(0)
    assert plain_largest >= b * t * vocab and largest == 0
    torch.testing.assert_close(logp, plain_logp, atol=1e-5, rtol=1e-5)
    for name, grad in plain_grads.items():
        torch.testing.assert_close(grads[name], grad, atol=1e-6, rtol=1e-4, msg=name)


def test_fast_backward_builds_one_vocabulary_gradient_and_keeps_no_gate_up_copy():
    """A tied head's and the lookup's gradients land in one [V, D] tensor, and no [2I, D] concatenation nor [n, I]
    activation product waits for the backward."""
    from torch.utils._python_dispatch import TorchDispatchMode

    model = ARCHITECTURES["qwen2"]().train()  # tied head
    vocab, width = model.config.vocab_size, model.config.hidden_size
    gate_up = (2 * model.config.intermediate_size, width)

    class VocabularyBuffers(TorchDispatchMode):
        """The storages of the [V, D]-sized tensors that operators return (views and in-place results share theirs)."""

        def __init__(self) -> None:
            super().__init__()
            self.storages: set[int] = set()

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            out = func(*args, **(kwargs or {}))
            for t in out if isinstance(out, (tuple, list)) else [out]:
                if isinstance(t, torch.Tensor) and t.numel() == vocab * width:
                    self.storages.add(t.untyped_storage().data_ptr())
            return out

    ids = torch.randint(3, vocab, (4, 6))
    mask = torch.ones_like(ids)
    saved: list[tuple[int, ...]] = []
    with torch.autograd.graph.saved_tensors_hooks(lambda t: saved.append(tuple(t.shape)) or t, lambda t: t):
        logp, _ = token_logprobs(model, ids[:, :3], mask[:, :3], ids[:, 3:], mask[:, 3:], fast=True)
    assert gate_up not in saved
    # SwiGLU keeps only [gate | up] a layer: neither silu(gate) nor the product [n, I] waits for the backward.
    intermediate = model.config.intermediate_size
    assert intermediate != width and not [s for s in saved if len(s) == 2 and s[1] == intermediate and s[0] != width]
    with VocabularyBuffers() as backward:
        logp.sum().backward()
    weight = model.model.embed_tokens.weight
    assert model.lm_head.weight is weight
    # Beside the weight's own storage (views of it feed the matmuls), one buffer: the head's gradient, which the lookup adds into.
    assert backward.storages - {weight.untyped_storage().data_ptr()} == {weight.grad.untyped_storage().data_ptr()}
    grad = weight.grad.clone()
    model.zero_grad()
    token_logprobs(model, ids[:, :3], mask[:, :3], ids[:, 3:], mask[:, 3:])[0].sum().backward()  # transformers' forward
    torch.testing.assert_close(grad, weight.grad, atol=1e-5, rtol=1e-4)


def test_swiglu_down_backward_is_the_derivative_of_its_forward():
    """SwiGLUDown's hand-written backward (silu'(g) = sig(g) (1 + g (1 - sig(g))), recomputed from [gate | up]) against
    finite differences in float64, bias included."""
    torch.manual_seed(0)
    gate_up = torch.randn(5, 2 * 3, dtype=torch.float64, requires_grad=True)
    down = torch.randn(4, 3, dtype=torch.float64, requires_grad=True)
    bias = torch.randn(4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(fast_kernels.SwiGLUDown.apply, (gate_up, down, bias))
    assert torch.autograd.gradcheck(lambda g, d: fast_kernels.SwiGLUDown.apply(g, d, None), (gate_up, down))


@pytest.mark.parametrize("keys", [1, 7, 15, 16, 40])  # both sides of SHORT_KEYS, where torch's own kernel takes over
def test_key_softmax_is_torchs_softmax_in_value_and_gradient(keys):
    """The written-out softmax and its hand-written backward, p (g - sum(g p)), against torch's, a masked key included."""
    torch.manual_seed(0)
    scores = torch.randn(6, 2, 3, keys)
    scores[..., 0] = float("-inf") if keys > 1 else 0.0
    weights = torch.randn(6, 2, 3, keys)
    ours, theirs = scores.clone().requires_grad_(), scores.clone().requires_grad_()
    (fast_kernels.key_softmax(ours) * weights).sum().backward()
    (torch.softmax(theirs, dim=-1, dtype=torch.float32) * weights).sum().backward()
    torch.testing.assert_close(fast_kernels.key_softmax(scores), torch.softmax(scores, dim=-1), atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(ours.grad, theirs.grad, atol=1e-6, rtol=1e-5)
