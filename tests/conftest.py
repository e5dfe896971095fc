"""Shared fixtures: a tiny untrained model and a small dataset, built locally (no hub)."""

import json
from pathlib import Path

import pytest
import torch

from grpo_lm.lm.tiny_model import build_model, build_tokenizer


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path_factory, monkeypatch):
    # Built-in models built by tests go to a per-session temporary cache, never ~/.cache.
    monkeypatch.setenv("GRPO_LM_CACHE", str(tmp_path_factory.getbasetemp() / "grpo_lm_cache"))
    torch.set_num_threads(min(2, torch.get_num_threads()))


@pytest.fixture(scope="session")
def tiny_model_dir(tmp_path_factory) -> Path:
    """An untrained character-level Llama saved like a hub checkpoint."""
    path = tmp_path_factory.mktemp("tiny_model")
    tokenizer = build_tokenizer()
    build_model(tokenizer, seed=0).save_pretrained(path)
    tokenizer.save_pretrained(path)
    return path


@pytest.fixture(scope="session")
def sevens_jsonl(tmp_path_factory) -> Path:
    """A JSONL task whose answer is always '777': a random model must discover the digit 7."""
    path = tmp_path_factory.mktemp("data") / "sevens.jsonl"
    rows = [{"prompt": f"q{i}:", "answer": "777", "source": "test"} for i in range(64)]
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


CHATML = ("{% for message in messages %}{{ '<|im_start|>' + message['role'] + '\n' + message['content'] + '<|im_end|>' + '\n' }}{% endfor %}"
          "{% if add_generation_prompt %}{{ '<|im_start|>assistant\n' }}{% endif %}")
"""Qwen's ChatML chat template (without its default system message)."""


@pytest.fixture(scope="session")
def tiny_chat_model_dir(tmp_path_factory) -> Path:
    """An untrained 2-layer Qwen2 (q/k/v biases: not a plain Llama) with a byte-level BPE tokenizer and a ChatML template,
    EOS <|im_end|> and pad <|endoftext|>, as Qwen's chat models have; saved like a hub checkpoint."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast, Qwen2Config, Qwen2ForCausalLM

    path = tmp_path_factory.mktemp("tiny_chat_model")
    # A byte-level BPE trained here, as Qwen's is: AutoTokenizer rebuilds Qwen2's tokenizer from its vocabulary and merges.
    specials = ["<|endoftext|>", "<|im_start|>", "<|im_end|>"]
    backend = Tokenizer(models.BPE())
    backend.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False)
    backend.decoder = decoders.ByteLevel()
    corpus = [f"system\nuser\nassistant\nWhat is {a}+{b}? {a + b}\n" for a in range(0, 100, 7) for b in range(0, 100, 11)]
    backend.train_from_iterator(corpus, trainers.BpeTrainer(vocab_size=300, special_tokens=specials,
                                                            initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), show_progress=False))
    tokenizer = PreTrainedTokenizerFast(tokenizer_object=backend, eos_token="<|im_end|>", pad_token="<|endoftext|>",
                                        additional_special_tokens=["<|im_start|>"], model_max_length=256)
    tokenizer.chat_template = CHATML
    config = Qwen2Config(vocab_size=len(tokenizer), hidden_size=64, intermediate_size=128, num_hidden_layers=2, num_attention_heads=4,
                         num_key_value_heads=2, max_position_embeddings=256, tie_word_embeddings=True, eos_token_id=tokenizer.eos_token_id,
                         pad_token_id=tokenizer.pad_token_id, bos_token_id=None)
    torch.manual_seed(0)
    Qwen2ForCausalLM(config).save_pretrained(path)
    tokenizer.save_pretrained(path)
    return path
