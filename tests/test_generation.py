"""Sampling, masking after EOS, and log-probs that agree with what generate sampled from."""

import torch
from transformers import AutoModelForCausalLM, AutoTokenizer

from grpo_lm.lm.generation import completion_mask, position_ids_from_mask, sample, token_logprobs


def load(path):
    return AutoModelForCausalLM.from_pretrained(path).eval(), AutoTokenizer.from_pretrained(path)


def test_tokenizer_round_trips_through_auto_tokenizer(tiny_model_dir):
    _, tok = load(tiny_model_dir)
    ids = tok("12+34= rev:abc", add_special_tokens=False)["input_ids"]
    assert len(ids) == len("12+34= rev:abc")  # one token per character
    assert tok.decode(ids) == "12+34= rev:abc"
    assert tok.pad_token == "<pad>" and tok.eos_token == "<eos>"


def test_completion_mask_keeps_the_first_eos_and_drops_the_rest():
    ids = torch.tensor([[4, 1, 4, 1], [1, 5, 5, 5], [4, 4, 4, 4]])
    mask, clipped = completion_mask(ids, eos_token_id=1)
    assert mask.tolist() == [[1, 1, 0, 0], [1, 0, 0, 0], [1, 1, 1, 1]]
    assert clipped.tolist() == [False, False, True]


def test_position_ids_ignore_left_padding():
    assert position_ids_from_mask(torch.tensor([[0, 0, 1, 1, 1], [1, 1, 1, 1, 1]])).tolist() == [[0, 0, 0, 1, 2], [0, 1, 2, 3, 4]]


def test_logprobs_match_the_sampling_distribution_under_left_padding(tiny_model_dir):
    model, tok = load(tiny_model_dir)
    prompts = ["1+1=", "12+34=", "rev:abcdef="]  # different lengths, so two of them are left-padded
    enc = tok(prompts, return_tensors="pt", padding=True, add_special_tokens=False)
    torch.manual_seed(0)
    out = model.generate(**enc, max_new_tokens=5, do_sample=True, top_k=0, temperature=0.7, pad_token_id=tok.pad_token_id,
                         eos_token_id=tok.eos_token_id, output_logits=True, return_dict_in_generate=True)
    comp = out.sequences[:, enc["input_ids"].shape[1]:]
    mask, _ = completion_mask(comp, tok.eos_token_id)
    logits = torch.stack(out.logits, dim=1).float() / 0.7  # [B, T, V]
    expected = torch.log_softmax(logits, -1).gather(-1, comp.unsqueeze(-1)).squeeze(-1)
    logp, entropy = token_logprobs(model, enc["input_ids"], enc["attention_mask"], comp, mask, temperature=0.7, with_entropy=True)
    assert torch.allclose(logp * mask, expected * mask, atol=1e-5)
    assert entropy is not None and (entropy >= 0).all()


def test_sample_pads_to_max_length_and_masks_after_eos(tiny_model_dir):
    model, tok = load(tiny_model_dir)
    torch.manual_seed(0)
    r = sample(model, tok, ["1+1="] * 6, max_completion_length=7)
    assert r.completion_ids.shape == (6, 7) and r.completion_mask.shape == (6, 7)
    assert ((r.completion_ids == tok.pad_token_id) | (r.completion_mask == 1)).all()
    assert r.clipped.tolist() == [(m == 1).all().item() and tok.eos_token_id not in ids.tolist()
                                  for m, ids in zip(r.completion_mask, r.completion_ids)]
    g1 = sample(model, tok, ["1+1=", "2+2="], max_completion_length=4, greedy=True)
    g2 = sample(model, tok, ["1+1=", "2+2="], max_completion_length=4, greedy=True)
    assert g1.texts == g2.texts
