"""Memory options: chunked log-probs and gradient checkpointing change memory, not values or gradients; peak memory is logged."""

import json

import pytest
import torch
from support import OLD_DEFAULTS, largest_saved
from transformers import AutoModelForCausalLM

from grpo_lm.config import GRPOConfig
from grpo_lm.lm.logprobs import token_logprobs
from grpo_lm.lm.models import add_lora_adapter, enable_gradient_checkpointing
from grpo_lm.lm.trainer import GRPOTrainer


def batch(seed=0):
    """Two left-padded prompts and 5-token completions, the second cut short by padding."""
    g = torch.Generator().manual_seed(seed)
    prompt_ids = torch.randint(3, 98, (2, 4), generator=g)
    prompt_mask = torch.tensor([[0, 1, 1, 1], [1, 1, 1, 1]])
    completion_ids = torch.randint(3, 98, (2, 5), generator=g)
    completion_mask = torch.tensor([[1, 1, 1, 1, 1], [1, 1, 1, 0, 0]])
    return prompt_ids, prompt_mask, completion_ids, completion_mask


def values_and_grads(model, chunk_size, temperature=0.7):
    """Log-probs, entropies and the gradient of a weighted log-prob sum, as the loss would take it."""
    model.zero_grad(set_to_none=True)
    logp, entropy = token_logprobs(model, *batch(), temperature=temperature, with_entropy=True, chunk_size=chunk_size)
    weights = torch.linspace(-1, 1, logp.numel()).view_as(logp)
    (logp * weights).sum().backward()
    grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    return logp.detach(), entropy, grads


@pytest.mark.parametrize("chunk_size", [1, 2, 5, 64])
def test_chunked_log_probs_and_gradients_equal_the_unchunked(tiny_model_dir, chunk_size):
    model = AutoModelForCausalLM.from_pretrained(tiny_model_dir).train()
    logp, entropy, grads = values_and_grads(model, 0)
    c_logp, c_entropy, c_grads = values_and_grads(model, chunk_size)
    torch.testing.assert_close(c_logp, logp, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(c_entropy, entropy, atol=1e-5, rtol=1e-5)
    assert c_grads.keys() == grads.keys() and len(grads) == len(list(model.parameters()))
    for name in grads:
        torch.testing.assert_close(c_grads[name], grads[name], atol=1e-6, rtol=1e-4, msg=name)


def test_chunked_backward_keeps_no_full_vocabulary_tensor(tiny_model_dir):
    model = AutoModelForCausalLM.from_pretrained(tiny_model_dir).train()
    vocab = model.config.vocab_size

    def largest_saved_vocab_tensor(chunk_size):
        """The most elements of any [..., vocab] tensor autograd keeps for the backward pass."""
        with largest_saved(vocab) as sizes:
            token_logprobs(model, *batch(), chunk_size=chunk_size)
        return max(sizes)

    b, t = batch()[2].shape
    assert largest_saved_vocab_tensor(0) >= b * t * vocab
    assert largest_saved_vocab_tensor(1) == 0  # each chunk's logits are recomputed in the backward, not stored


@pytest.mark.parametrize("lora", [False, True], ids=["full", "lora"])
def test_gradient_checkpointing_gives_the_same_gradients(tiny_model_dir, lora):
    def grads(checkpointing):
        model = AutoModelForCausalLM.from_pretrained(tiny_model_dir)
        if checkpointing:
            enable_gradient_checkpointing(model)
        if lora:
            torch.manual_seed(0)  # the same adapter initialisation both times
            model = add_lora_adapter(model, r=4, alpha=8, dropout=0.0, target_modules=[])
            for name, p in model.named_parameters():
                if "lora_B" in name:  # peft starts B at 0, where A would get no gradient
                    torch.nn.init.normal_(p, std=0.02, generator=torch.Generator().manual_seed(len(name)))
        assert any(getattr(m, "gradient_checkpointing", False) for m in model.modules()) == checkpointing
        return values_and_grads(model.train(), chunk_size=2)[2]

    plain, checkpointed = grads(False), grads(True)
    assert plain.keys() == checkpointed.keys()
    assert all("lora_" in name for name in plain) if lora else len(plain) > 20  # under LoRA only the adapter gets gradients
    for name in plain:
        torch.testing.assert_close(checkpointed[name], plain[name], atol=1e-6, rtol=1e-4, msg=name)
        assert plain[name].abs().max() > 0, name


def test_memory_options_leave_the_run_unchanged_and_peak_memory_is_logged(tiny_model_dir, sevens_jsonl, tmp_path):
    rows = {}
    for name, kw in {"plain": {}, "slim": dict(gradient_checkpointing=True, logprob_chunk_size=3)}.items():
        cfg = GRPOConfig(**{**OLD_DEFAULTS, **dict(
                model_name_or_path=str(tiny_model_dir), dataset_name=str(sevens_jsonl), output_dir=str(tmp_path / name),
                         reward_funcs=["length_penalty"], reward_kwargs={"length_penalty": {"target": 2}}, num_generations=4,
                         prompts_per_step=4, max_completion_length=4, max_steps=6, num_eval_prompts=4, eval_strategy="no", save_steps=0,
                         log_completions_steps=0, learning_rate=1e-3, warmup_steps=0, beta=0.04, num_iterations=2,
                         fast_decoder=False, **kw)})  # the slim options take the model's own forward; so does plain here, for like with like
        GRPOTrainer(args=cfg, log=lambda *_: None).train()
        rows[name] = [json.loads(line) for line in (tmp_path / name / "metrics.jsonl").read_text().splitlines()]
    for a, b in zip(rows["plain"], rows["slim"]):
        assert a.keys() == b.keys()
        for key in ("reward", "loss", "entropy", "approx_kl", "kl", "grad_norm", "completions/mean_length"):
            if key not in a:  # 3 rounds of 2 steps (num_iterations 2): a round's reward and lengths are in its first step's row
                continue
            assert b[key] == pytest.approx(a[key], rel=1e-4, abs=1e-6), (a["step"], key)
        assert 10 < b["memory/peak_mb"] < 1e6  # process peak RSS on this CPU, in MiB
