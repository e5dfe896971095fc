"""Resolving ``model_name_or_path`` to a loaded causal LM and a tokenizer ready for GRPO."""

from __future__ import annotations

import copy
from collections.abc import Callable
from pathlib import Path

import torch
from datasets import Dataset
from peft import LoraConfig, PeftModel, get_peft_model, set_peft_model_state_dict
from peft.utils import SAFETENSORS_WEIGHTS_NAME
from safetensors.torch import load_file
from transformers import AutoModelForCausalLM, AutoTokenizer, PreTrainedModel, PreTrainedTokenizerBase

from grpo_lm.checkpoints import list_checkpoints
from grpo_lm.errors import ConfigError
from grpo_lm.lm.fetch import FETCHABLE, resolve_fetched
from grpo_lm.lm.gguf import check_gguf_file, convert_gguf, converted_dir, is_gguf_name
from grpo_lm.lm.tiny_model import BUILTIN_TINY, builtin_tiny, cache_root

DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


def hub_reachable(timeout: float = 3.0) -> bool:
    """Whether the hub's host name resolves, within ``timeout`` seconds.

    Without this, a hub id on a machine with no network spends about 50 s in the hub client's
    retries before failing. A failed lookup is immediate, so the probe costs nothing when offline.
    """
    import socket
    import threading
    from urllib.parse import urlparse

    from huggingface_hub import constants

    if constants.HF_HUB_OFFLINE:
        return False
    host = urlparse(constants.ENDPOINT).hostname or "huggingface.co"
    found: list[bool] = []

    def lookup() -> None:
        try:
            socket.getaddrinfo(host, 443)
            found.append(True)
        except OSError:
            found.append(False)

    worker = threading.Thread(target=lookup, daemon=True)  # getaddrinfo has no timeout of its own
    worker.start()
    worker.join(timeout)
    return bool(found and found[0])


def resolve_model_path(
    model_name_or_path: str,
    *,
    train: Dataset,
    data_key: str,
    warmstart_target_accuracy: float,
    warmstart_max_steps: int,
    max_completion_length: int,
    warmstart_learning_rate: float = 1e-3,
    gguf_file: str | None = None,
    progress: Callable[[int, float], None] | None = None,
    log: Callable[[str], None] | None = None,
) -> str:
    """A local directory or hub id for ``from_pretrained``: ``builtin:tiny`` is built (or found in the cache), a fetched
    model's name (``grpo-lm fetch``) is its cached directory, and a GGUF file (a ``.gguf`` path, or ``gguf_file`` inside
    the directory) is dequantized once into the cache; ``log`` is told of a build or a conversion."""
    if model_name_or_path == BUILTIN_TINY:
        return str(builtin_tiny(train, data_key, target_accuracy=warmstart_target_accuracy, max_steps=warmstart_max_steps,
                                max_completion_length=max_completion_length, learning_rate=warmstart_learning_rate,
                                progress=progress, log=log))
    path = Path(model_name_or_path).expanduser()
    if model_name_or_path in FETCHABLE and not path.exists():
        if gguf_file:
            raise ConfigError(f"gguf_file: '{model_name_or_path}' is a fetched model, already converted; leave gguf_file out")
        return str(resolve_fetched(model_name_or_path))
    if gguf_file or is_gguf_name(model_name_or_path):
        if gguf_file:
            if not path.is_dir():
                raise ConfigError(f"gguf_file: '{model_name_or_path}' is not a local directory; GGUF files load from a local path "
                                  "(download the file first)")
            path = path / gguf_file
        check_gguf_file(path, "gguf_file" if gguf_file else "model_name_or_path")
        return str(convert_gguf(path, converted_dir(path, cache_root()), log=log, option="gguf_file" if gguf_file else "model_name_or_path"))
    looks_local = path.exists() or model_name_or_path.startswith((".", "/", "~")) or model_name_or_path.count("/") > 1
    if looks_local and not (path / "config.json").is_file():
        raise ConfigError(f"model_name_or_path: '{model_name_or_path}' is not a model directory (no config.json there)"
                          f"{_run_directory_hint(path)}")
    return str(path) if looks_local else model_name_or_path


def _run_directory_hint(path: Path) -> str:
    """For a grpo-lm run directory given as a model: the model inside it to give instead (its final model, else its newest checkpoint's)."""
    if (path / "final").is_dir():
        return f"; it is a grpo-lm run directory: use {path / 'final'}"
    checkpoints = [c for c in list_checkpoints(path) if (c / "model").is_dir()]
    if checkpoints:
        return f"; it is a grpo-lm run directory with no final model yet: use {checkpoints[-1] / 'model'}"
    return ""


def load_model_and_tokenizer(
    path: str, *, dtype: str = "float32", trust_remote_code: bool = False, tokenizer: PreTrainedTokenizerBase | None = None
) -> tuple[PreTrainedModel, PreTrainedTokenizerBase]:
    """Load with ``from_pretrained`` (the tokenizer too, unless one is given); see :func:`ready_tokenizer`.

    Weights load only from safetensors files: a ``pytorch_model.bin`` is a pickle, which can run
    code when it is loaded, so a model that ships only that is refused with a one-line error.
    """
    local = Path(path)
    if local.is_dir() and any(local.glob("pytorch_model*.bin")) and not any(local.glob("*.safetensors")):
        raise ConfigError(f"model_name_or_path: '{path}' has only pickled pytorch_model.bin weights, which can run code when loaded; "
                          "convert them to safetensors (save_pretrained writes them)")
    # A hub id with no hub in reach can still be in the local hub cache; look only there.
    offline = not local.is_dir() and not hub_reachable()
    try:
        if tokenizer is None:
            tokenizer = AutoTokenizer.from_pretrained(path, trust_remote_code=trust_remote_code, local_files_only=offline)
        model = AutoModelForCausalLM.from_pretrained(path, dtype=DTYPES[dtype], trust_remote_code=trust_remote_code,
                                                     use_safetensors=True, local_files_only=offline)
    except (OSError, ValueError) as exc:
        if offline:
            raise ConfigError(f"model_name_or_path: '{path}' is not a local directory, the hub cannot be reached from here and it is not "
                              "in the local hub cache; give a local path") from None
        first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ConfigError(
            f"model_name_or_path: could not load '{path}' as a local directory or from the hub ({first_line[:200]})"
        ) from None
    return model, ready_tokenizer(tokenizer, path)


def load_tokenizer(path: str, *, trust_remote_code: bool = False) -> PreTrainedTokenizerBase:
    """The tokenizer saved with a model (for a model passed in memory), ready for GRPO; errors name the path."""
    offline = not Path(path).is_dir() and not hub_reachable()
    try:
        tokenizer = AutoTokenizer.from_pretrained(path, trust_remote_code=trust_remote_code, local_files_only=offline)
    except (OSError, ValueError, TypeError):
        raise ConfigError(f"processing_class: no tokenizer could be loaded from '{path}' (the model's name_or_path); "
                          "pass the tokenizer as processing_class") from None
    return ready_tokenizer(tokenizer, path)


def ready_tokenizer(tokenizer: PreTrainedTokenizerBase, name: str) -> PreTrainedTokenizerBase:
    """Check the tokenizer can end a completion (an EOS token), pad with EOS where it has no pad token, and pad on the left."""
    if not isinstance(tokenizer, PreTrainedTokenizerBase):
        raise ConfigError(f"processing_class: expected a transformers tokenizer, got {type(tokenizer).__name__}")
    if tokenizer.eos_token_id is None:
        raise ConfigError(f"model_name_or_path: the tokenizer of '{name}' has no EOS token, so completions could never end")
    if tokenizer.pad_token_id is None:
        # Padding positions are masked everywhere, so any id will do; EOS is the usual choice.
        tokenizer.pad_token = tokenizer.eos_token
    tokenizer.padding_side = "left"
    return tokenizer


def enable_gradient_checkpointing(model: PreTrainedModel) -> None:
    """Recompute decoder-layer activations in the backward pass, non-reentrant.

    Non-reentrant checkpointing propagates gradients to parameters inside a checkpointed layer even
    when its inputs need none, which is the case for a frozen base under a LoRA adapter.
    """
    if not model.supports_gradient_checkpointing:
        raise ConfigError(f"gradient_checkpointing: {type(model).__name__} does not support it; set gradient_checkpointing: false")
    kwargs = {"use_reentrant": False}
    # transformers 5.x renamed the method; the old name still works there but warns, and is gone in v6.
    if hasattr(model, "activation_checkpointing_enable"):
        model.activation_checkpointing_enable(activation_checkpointing_kwargs=kwargs)
    else:
        model.gradient_checkpointing_enable(gradient_checkpointing_kwargs=kwargs)


def add_lora_adapter(model: PreTrainedModel, *, r: int, alpha: int, dropout: float, target_modules: list[str],
                     config: LoraConfig | None = None) -> PeftModel:
    """Freeze ``model`` and wrap it in a trainable LoRA adapter (peft); no target modules means peft's ``all-linear``.

    ``all-linear`` puts an adapter on every linear layer except the output head, which is what the
    LoRA papers found to work best at a given parameter budget, and needs no per-architecture list.
    A ``config`` (the API's ``peft_config``) is used as it is instead of the other arguments.
    """
    if config is None:
        config = LoraConfig(r=r, lora_alpha=alpha, lora_dropout=dropout, target_modules=target_modules or "all-linear", task_type="CAUSAL_LM")
    try:
        return get_peft_model(model, config)
    except ValueError as exc:
        raise ConfigError(f"lora_target_modules: {str(exc).strip().splitlines()[0][:200]}; name linear layers of the model") from None


def load_adapter_weights(model: PeftModel, directory: Path) -> None:
    """Load the adapter that ``model.save_pretrained(directory)`` wrote into ``model``'s own adapter, every weight accounted for."""
    weights = load_file(directory / SAFETENSORS_WEIGHTS_NAME)
    result = set_peft_model_state_dict(model, weights)
    missing = [k for k in result.missing_keys if "lora_" in k]
    if missing or result.unexpected_keys:
        raise ConfigError(f"resume: the adapter in '{directory}' does not match this run's LoRA options "
                          f"({len(missing)} missing, {len(result.unexpected_keys)} unexpected weights); resume with the options it was trained with")


def save_policy(policy: PreTrainedModel | PeftModel, tokenizer: PreTrainedTokenizerBase, directory: Path, *, merge: bool,
                state_dict: dict[str, torch.Tensor] | None = None, in_place: bool = False) -> PreTrainedModel | PeftModel:
    """Write ``policy`` and ``tokenizer`` to ``directory`` as a run's final/ holds them, and return the model written: the
    model (``state_dict``: its full weights, assembled from FSDP2's shards), or under LoRA its adapter, or with ``merge`` the
    adapter folded into a plain model that loads without peft. The merge is done in place when ``in_place`` (training is
    over: no copy of the model), else on a copy, so that the policy keeps its adapter and can go on training."""
    if merge and isinstance(policy, PeftModel):
        policy = (policy if in_place else copy.deepcopy(policy)).merge_and_unload()
    policy.save_pretrained(directory, state_dict=state_dict)
    tokenizer.save_pretrained(directory)
    return policy
