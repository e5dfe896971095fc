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
