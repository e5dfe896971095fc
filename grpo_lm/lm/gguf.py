"""GGUF files as models: dequantized once into a plain transformers directory, cached by the file's digest.

transformers, with the ``gguf`` package, reads a GGUF file's config, tokenizer (chat template
included) and tensors, and dequantizes the weights to float32. The model it returns carries a
``quantization_config`` and refuses ``save_pretrained``, so it could write neither checkpoints
nor ``final/``. Here the dequantized weights are loaded into a model built from the same config
without that entry and saved, with the tokenizer, as an ordinary safetensors directory under
``<cache>/gguf/<name>-<sha256 prefix>/``. A run then loads that directory like any other model:
in the configured dtype, in seconds after the first time, through ``fast_decoder`` when the
architecture is one it covers, and its checkpoints and ``final/`` load with
``AutoModelForCausalLM.from_pretrained``.

A file that is not GGUF, or is cut short, a missing ``gguf`` package and an architecture that
transformers cannot read are each one :class:`~grpo_lm.errors.ConfigError` naming the file and the
fix, raised before the run's output directory is touched.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import shutil
from collections.abc import Callable
from pathlib import Path

from grpo_lm.errors import ConfigError

GGUF_MAGIC = b"GGUF"
DONE_MARKER = "grpo_lm_gguf.json"  # written last: a directory without it is a conversion that did not finish
INSTALL_HINT = "pip install 'grpo-lm[gguf]' (or pip install gguf)"


def is_gguf_name(name: str) -> bool:
    """Whether ``model_name_or_path`` names a GGUF file (by its suffix, as llama.cpp and the hub name them)."""
    return name.lower().endswith(".gguf")


def file_sha256(path: Path, chunk: int = 1 << 22) -> str:
    """Hex SHA-256 of a file, read 4 MiB at a time (about 0.2 s for a 100 MB model here)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def check_gguf_file(path: Path, option: str = "model_name_or_path") -> None:
    """Refuse a missing file, one without the GGUF magic, or a missing ``gguf`` package, with one line each."""
    if not path.is_file():
        raise ConfigError(f"{option}: '{path}' does not exist or is not a file; give the path of a .gguf file")
    with open(path, "rb") as f:
        if f.read(4) != GGUF_MAGIC:
            raise ConfigError(f"{option}: '{path}' is not a GGUF file (it does not start with the GGUF magic bytes); "
                              "give a .gguf model file, or download it again")
    if importlib.util.find_spec("gguf") is None:
        raise ConfigError(f"{option}: loading '{path.name}' needs the gguf package, which is not installed; {INSTALL_HINT}")


def converted_dir(path: Path, cache: Path) -> Path:
    """Where the dequantized copy of ``path`` lives: named for the file and keyed by its content."""
    return cache / "gguf" / f"{path.stem}-{file_sha256(path)[:16]}"


def is_converted(directory: Path) -> bool:
    """Whether ``directory`` holds a finished conversion (its marker is written after every other file)."""
    return (directory / DONE_MARKER).is_file() and (directory / "config.json").is_file()


def damaged_weights(directory: Path) -> list[str]:
    """The safetensors files of a finished conversion whose content no longer matches the digest written beside them."""
    recorded = json.loads((directory / DONE_MARKER).read_text()).get("weights", {})
    return [name for name, digest in recorded.items() if not (directory / name).is_file() or file_sha256(directory / name) != digest]


def convert_gguf(path: Path, out: Path, log: Callable[[str], None] | None = None, option: str = "model_name_or_path") -> Path:
    """Dequantize the GGUF file ``path`` into a transformers directory ``out`` (model and tokenizer), unless it is there already.

    The copy is written beside ``out`` and renamed into place, so a crash never leaves half a model
    that a later run would take for whole.
    """
    path = path.resolve()
    check_gguf_file(path, option)
    if is_converted(out):
        return out
    import torch
    from transformers import AutoModelForCausalLM, AutoTokenizer

    if log is not None:
        log(f"Dequantizing {path.name} to a plain transformers model (once; cached in {out}) ...")
    try:
        tokenizer = AutoTokenizer.from_pretrained(path.parent, gguf_file=path.name)
        quantized = AutoModelForCausalLM.from_pretrained(path.parent, gguf_file=path.name, dtype=torch.float32)
    except Exception as exc:  # noqa: BLE001 - the gguf reader and transformers raise many types for a bad file
        text = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else type(exc).__name__
        if "not supported" in text.lower() or "architecture" in text.lower():
            raise ConfigError(f"{option}: transformers cannot load the model in '{path.name}' ({text}); "
                              "convert it to a transformers model directory, or use a supported architecture (Llama, Mistral, Qwen2, ...)") from None
        raise ConfigError(f"{option}: '{path}' could not be read as GGUF ({type(exc).__name__}: {text}); "
                          "the file may be truncated or damaged: download it again") from None
    config = quantized.config
    if hasattr(config, "quantization_config"):
        del config.quantization_config  # what makes transformers refuse to save: the weights are already plain float32 here
    with torch.device("meta"):  # no second random initialisation of 100M+ parameters: the state dict fills it
        model = AutoModelForCausalLM.from_config(config, dtype=torch.float32)
    model.load_state_dict(quantized.state_dict(), assign=True, strict=True)
    model.tie_weights()
    staging = out.with_name(out.name + ".partial")
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    model.save_pretrained(staging, safe_serialization=True)
    tokenizer.save_pretrained(staging)
    weights = {f.name: file_sha256(f) for f in sorted(staging.glob("*.safetensors"))}
    (staging / DONE_MARKER).write_text(json.dumps({"source": str(path), "sha256": file_sha256(path), "weights": weights}, indent=2) + "\n")
    shutil.rmtree(out, ignore_errors=True)
    staging.rename(out)
    return out
