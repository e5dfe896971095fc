"""Sampling, masking after EOS, and log-probs that agree with what generate sampled from."""

import torch
from support import assert_same_scores, scores_and_grads
from transformers import AutoModelForCausalLM, AutoTokenizer

from grpo_lm.lm.chat import end_of_turn_token_id
from grpo_lm.lm.generation import (
    Rollout,
    completion_mask,
    eos_token_ids,
    generate_keywords,
    position_ids_from_mask,
    prompts_in_groups,
    sample,
    select_rollouts,
    stop_token_ids,
)
from grpo_lm.lm.logprobs import token_logprobs
from grpo_lm.lm.preparation import stop_at_end_of_turn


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


def test_sample_trims_to_the_longest_completion_and_masks_after_eos(tiny_model_dir):
    model, tok = load(tiny_model_dir)
    torch.manual_seed(0)
    r = sample(model, tok, ["1+1="] * 6, max_completion_length=7)
    assert r.completion_ids.shape == r.completion_mask.shape == (6, int(r.lengths.max()))
    assert r.completion_ids.shape[1] <= 7
    assert ((r.completion_ids == tok.pad_token_id) | (r.completion_mask == 1)).all()
    assert r.clipped.tolist() == [(m == 1).all().item() and tok.eos_token_id not in ids.tolist()
                                  for m, ids in zip(r.completion_mask, r.completion_ids)]
    g1 = sample(model, tok, ["1+1=", "2+2="], max_completion_length=4, greedy=True)
    g2 = sample(model, tok, ["1+1=", "2+2="], max_completion_length=4, greedy=True)
    assert g1.texts == g2.texts


def test_select_rollouts_pads_prompts_left_and_completions_right():
    def rollout(prompt: list[int], completion: list[int], eos: bool) -> Rollout:
        ids = torch.tensor([completion])
        return Rollout(torch.tensor([prompt]), torch.ones(1, len(prompt), dtype=torch.long), ids,
                       torch.ones_like(ids), ["x"], torch.tensor([not eos]))

    merged = select_rollouts([(rollout([5, 6, 7], [8, 1], eos=True), [0]), (rollout([5], [8, 9, 9, 1], eos=True), [0])], pad_token_id=0)
    assert merged.prompt_ids.tolist() == [[5, 6, 7], [0, 0, 5]] and merged.prompt_mask.tolist() == [[1, 1, 1], [0, 0, 1]]
    assert merged.completion_ids.tolist() == [[8, 1, 0, 0], [8, 9, 9, 1]]
    assert merged.completion_mask.tolist() == [[1, 1, 0, 0], [1, 1, 1, 1]] and merged.lengths.tolist() == [2, 4]


def test_shared_prompt_forward_gives_the_plain_log_probs_and_gradients(tiny_model_dir):
    model, tok = load(tiny_model_dir)
    torch.manual_seed(0)
    prompts = [p for p in ["1+1=", "12+34=", "7+5="] for _ in range(4)]  # 3 groups of G = 4, left-padded to different widths
    r = sample(model, tok, prompts, max_completion_length=6, temperature=1.0)
    plain = scores_and_grads(model, r, group_size=1)
    assert_same_scores(plain, scores_and_grads(model, r, group_size=4), r.completion_mask)
    plain_grads = plain[2]
    assert any(float(g.abs().max()) > 0 for g in plain_grads.values())


def test_a_shared_prefill_samples_what_the_plain_one_does(tiny_model_dir, monkeypatch):
    """group_size prefills each distinct prompt once; seeded alike, the samples are the same tokens."""
    import grpo_lm.lm.generation as generation

    model, tok = load(tiny_model_dir)
    calls = []
    real = generation.shared_prompt_cache
    monkeypatch.setattr(generation, "shared_prompt_cache", lambda *a, **k: calls.append(a[1].shape) or real(*a, **k))
    prompts = [p for p in ["1+1=", "12+34=", "7+5="] for _ in range(4)]  # left-padded to different widths
    for seed in range(3):
        torch.manual_seed(seed)
        plain = sample(model, tok, prompts, max_completion_length=6, temperature=1.0)
        torch.manual_seed(seed)
        shared = sample(model, tok, prompts, max_completion_length=6, temperature=1.0, group_size=4)
        assert shared.completion_id_lists() == plain.completion_id_lists() and shared.texts == plain.texts
        assert torch.equal(shared.prompt_ids, plain.prompt_ids) and torch.equal(shared.clipped, plain.clipped)
    assert calls == [torch.Size([12, 6])] * 3  # the shared path ran, on all B = 12 rows, prefilling N = 3
    # Not in runs of G equal prompts, or a prompt of one token: the plain prefill, the same samples.
    for rows in ([p for p in ["1+1=", "12+34="] for _ in range(2)] * 2, [p for p in ["7", "12+34="] for _ in range(4)]):
        torch.manual_seed(0)
        plain = sample(model, tok, rows, max_completion_length=6)
        torch.manual_seed(0)
        assert sample(model, tok, rows, max_completion_length=6, group_size=len(rows) // 2).completion_id_lists() == plain.completion_id_lists()
    assert len(calls) == 3


def test_prompts_in_groups_needs_runs_of_equal_rows():
    ids = torch.tensor([[1, 2], [1, 2], [3, 4], [3, 4]])
    mask = torch.ones_like(ids)
    assert prompts_in_groups(ids, mask, 2)
    assert not prompts_in_groups(ids, mask, 4)  # [1, 2] and [3, 4] are not one prompt
    assert not prompts_in_groups(ids[:3], mask[:3], 2)  # 3 rows are no whole number of groups


def test_eos_may_come_first_unless_min_new_tokens_forbids_it(tiny_model_dir):
    """TRL sets no min_new_tokens: a completion may be EOS alone (length 1), on both decoders; min_new_tokens 1 forbids it."""
    model, tok = load(tiny_model_dir)
    with torch.no_grad():
        model.lm_head.weight[tok.eos_token_id] *= 0  # EOS's logit 0 against the untrained model's others: likely, never certain
    for fast in (True, False):
        torch.manual_seed(0)
        free = sample(model, tok, ["1+1="] * 64, max_completion_length=3, fast=fast, min_new_tokens=0)
        torch.manual_seed(0)
        held = sample(model, tok, ["1+1="] * 64, max_completion_length=3, fast=fast, min_new_tokens=1)
        assert (free.lengths == 1).any() and (free.completion_ids[free.lengths == 1, 0] == tok.eos_token_id).all(), fast
        assert (held.lengths >= 2).all(), fast


def test_stop_token_ids_are_trls_list():
    """TRL 1.20's eos_token_ids: the generation config's ids (one or a list), the end-of-turn token appended for chat data, and
    the tokenizer's EOS first unless the list has it; no id twice."""
    assert stop_token_ids(2, None) == [2]
    assert stop_token_ids(2, 2) == [2]
    assert stop_token_ids(2, [5, 2]) == [5, 2]  # the tokenizer's EOS is already listed: the order stays the config's
    assert stop_token_ids(2, [5, 6]) == [2, 5, 6]
    assert stop_token_ids(2, 5, end_of_turn=9) == [2, 5, 9]
    assert stop_token_ids(2, [2, 9], end_of_turn=9) == [2, 9]
    assert stop_token_ids(None, None, end_of_turn=9) == [9]


def test_completion_mask_ends_at_the_first_of_two_eos_ids():
    ids = torch.tensor([[4, 7, 4, 1], [1, 7, 5, 5], [4, 4, 4, 4], [4, 4, 4, 7]])
    mask, clipped = completion_mask(ids, eos_token_id=[1, 7])
    assert mask.tolist() == [[1, 1, 0, 0], [1, 0, 0, 0], [1, 1, 1, 1], [1, 1, 1, 1]]
    assert clipped.tolist() == [False, False, True, False]


def test_a_model_that_declares_two_eos_ids_stops_at_each(tiny_model_dir):
    """A generation_config listing a second EOS id (an end-of-turn token, say): generate stops a row there too, and the mask
    and "clipped" agree, where the tokenizer's EOS alone would run past it."""
    model, tok = load(tiny_model_dir)
    torch.manual_seed(0)
    drawn = sample(model, tok, ["1+1="] * 16, max_completion_length=6).completion_ids[:, 1:].flatten().tolist()
    second = max(set(drawn) - {tok.eos_token_id, tok.pad_token_id}, key=drawn.count)  # a token the model draws often
    model.generation_config.eos_token_id = [tok.eos_token_id, second]
    assert eos_token_ids(model, tok) == [tok.eos_token_id, second]
    torch.manual_seed(0)
    r = sample(model, tok, ["1+1="] * 16, max_completion_length=6)
    ends = [ids[n - 1] for ids, n in zip(r.completion_ids.tolist(), r.lengths.tolist())]
    assert second in ends
    assert all(not {tok.eos_token_id, second} & set(ids[:n - 1]) for ids, n in zip(r.completion_ids.tolist(), r.lengths.tolist()))
    assert r.clipped.tolist() == [e not in (tok.eos_token_id, second) for e in ends]


def test_the_chat_templates_end_of_turn_token_joins_the_eos_ids(tiny_model_dir):
    """TRL 1.20 also stops conversational completions at the token the chat template ends an assistant's turn with, where that
    is not the EOS: it is appended to the model's generation_config (once). The built-in template ends the turn with the EOS."""
    model, tok = load(tiny_model_dir)
    assert end_of_turn_token_id(tok) in (None, tok.eos_token_id)
    stop_at_end_of_turn(model, tok)
    assert eos_token_ids(model, tok) == [tok.eos_token_id]
    tok.add_special_tokens({"additional_special_tokens": ["<end>"]})
    end = tok.convert_tokens_to_ids("<end>")
    tok.chat_template = ("{% for m in messages %}{{ m['role'] + ': ' + m['content'] }}{% if m['role'] == 'assistant' %}<end> {% endif %}"
                         "{% endfor %}")
    assert end_of_turn_token_id(tok) == end != tok.eos_token_id  # the last token after the reply that is not whitespace
    stop_at_end_of_turn(model, tok)
    stop_at_end_of_turn(model, tok)
    assert model.generation_config.eos_token_id == [tok.eos_token_id, end] and eos_token_ids(model, tok) == [tok.eos_token_id, end]
    tok.chat_template = "{% for m in messages %}{{ m['role'] + ': ' + m['content'] + ' ' }}{% endfor %}"
    assert end_of_turn_token_id(tok) is None  # nothing special after the reply


def test_a_checkpoints_repetition_penalty_does_not_apply_and_generation_kwargs_do(tiny_model_dir):
    """TRL passes repetition_penalty (1.0) explicitly, so a checkpoint's own (Qwen2.5-Instruct ships 1.05) is not applied, in
    sampling or greedy decoding; the config's repetition_penalty and generation_kwargs reach generate."""
    model, tok = load(tiny_model_dir)
    prompts = ["1+1=", "12+34=", "7+5="] * 4

    def draw(**kw):
        torch.manual_seed(0)
        return sample(model, tok, prompts, max_completion_length=8, temperature=0.3, **kw).completion_ids

    plain, greedy = draw(), draw(greedy=True)
    model.generation_config.repetition_penalty = 3.0
    assert torch.equal(draw(), plain) and torch.equal(draw(greedy=True), greedy)
    model.generation_config.repetition_penalty = None
    assert not torch.equal(draw(greedy=True, repetition_penalty=3.0), greedy)
    digits = tok.convert_tokens_to_ids(list("0123456789"))
    suppressed = draw(generation_kwargs={"suppress_tokens": digits})
    assert not set(suppressed.flatten().tolist()) & set(digits) and set(plain.flatten().tolist()) & set(digits)


def test_generate_keywords_are_explicit_and_greedy_drops_the_warpers():
    assert generate_keywords(greedy=False) == {"temperature": 1.0, "top_p": 1.0, "top_k": 0, "repetition_penalty": 1.0}  # no min_p
    assert generate_keywords(greedy=False, min_p=0.1, generation_kwargs={"top_k": 5, "typical_p": 0.9}) == {
        "temperature": 1.0, "top_p": 1.0, "top_k": 5, "repetition_penalty": 1.0, "min_p": 0.1, "typical_p": 0.9}  # the kwargs win
    assert generate_keywords(greedy=True, temperature=0.5, min_p=0.1, generation_kwargs={"typical_p": 0.9}) == {"repetition_penalty": 1.0}
