"""Resolving ``model_name_or_path`` to a loaded causal LM and a tokenizer ready for GRPO."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import torch
from datasets import Dataset
from transformers import AutoModelForCausalLM, AutoTokenizer, PreTrainedModel, PreTrainedTokenizerBase

from grpo_lm.errors import ConfigError
from grpo_lm.lm.tiny_model import BUILTIN_TINY, builtin_tiny

DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


def resolve_model_path(
    model_name_or_path: str,
    *,
    train: Dataset,
    data_key: str,
    warmstart_target_accuracy: float,
    warmstart_max_steps: int,
    max_completion_length: int,
    progress: Callable[[int, float], None] | None = None,
) -> str:
    """A local directory or hub id for ``from_pretrained``; ``builtin:tiny`` is built (or found in the cache)."""
    if model_name_or_path == BUILTIN_TINY:
        return str(builtin_tiny(train, data_key, target_accuracy=warmstart_target_accuracy, max_steps=warmstart_max_steps,
                                max_completion_length=max_completion_length, progress=progress))
    path = Path(model_name_or_path).expanduser()
    looks_local = path.exists() or model_name_or_path.startswith((".", "/", "~")) or model_name_or_path.count("/") > 1
    if looks_local and not (path / "config.json").is_file():
        raise ConfigError(f"model_name_or_path: '{model_name_or_path}' is not a model directory (no config.json there)")
    return str(path) if looks_local else model_name_or_path


def load_model_and_tokenizer(
    path: str, *, dtype: str = "float32", trust_remote_code: bool = False
) -> tuple[PreTrainedModel, PreTrainedTokenizerBase]:
    """Load with ``from_pretrained``; a tokenizer without a pad token pads with its EOS token.

    Weights load only from safetensors files: a ``pytorch_model.bin`` is a pickle, which can run
    code when it is loaded, so a model that ships only that is refused with a one-line error.
    """
    local = Path(path)
    if local.is_dir() and any(local.glob("pytorch_model*.bin")) and not any(local.glob("*.safetensors")):
        raise ConfigError(f"model_name_or_path: '{path}' has only pickled pytorch_model.bin weights, which can run code when loaded; "
                          "convert them to safetensors (save_pretrained writes them)")
    try:
        tokenizer = AutoTokenizer.from_pretrained(path, trust_remote_code=trust_remote_code)
        model = AutoModelForCausalLM.from_pretrained(path, dtype=DTYPES[dtype], trust_remote_code=trust_remote_code,
                                                     use_safetensors=True)
    except (OSError, ValueError) as exc:
        first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ConfigError(
            f"model_name_or_path: could not load '{path}' as a local directory or from the hub ({first_line[:200]})"
        ) from None
    if tokenizer.eos_token_id is None:
        raise ConfigError(f"model_name_or_path: the tokenizer of '{path}' has no EOS token, so completions could never end")
    if tokenizer.pad_token_id is None:
        # Padding positions are masked everywhere, so any id will do; EOS is the usual choice.
        tokenizer.pad_token = tokenizer.eos_token
    tokenizer.padding_side = "left"
    return model, tokenizer
