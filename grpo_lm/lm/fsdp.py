"""FSDP2 for the LM trainer: PyTorch's ``fully_shard`` driven directly, on any device, with DCP checkpoints.

What is sharded, and how:

* **Parameters, gradients, optimizer state.** Each decoder layer (the model's ``_no_split_modules``
  classes) is one ``fully_shard`` unit and the rest of the model (embeddings, final norm, output
  head, tied or not) the root unit, over a 1-D device mesh of all processes: gloo on CPU
  processes, NCCL on GPUs. Every process holds 1/N of each tensor; a unit's parameters are
  all-gathered for its forward and, with ``full_shard``, again for its backward
  (``shard_grad_op`` keeps them gathered from forward to backward: more memory, fewer gathers).
  accelerate keeps the launch and the process group; its FSDP plugin is not used, because its
  state never selects FSDP on CPU processes, and one path for every device is the tested one.
* **Gradients are summed, not averaged.** Every loss is already normalised by the global batch
  (:mod:`grpo_lm.lm.distributed`), so the reduce-scatter is a plain sum (divide factor 1). Several
  backward passes per update (gradient accumulation, micro-batches) accumulate into the sharded
  gradients, so they change memory, not the update.
* **Scoring runs inside the root's forward** (:func:`scoring`): chunked log-probs call the decoder
  and the output head directly, and would otherwise meet the root's parameters still sharded.
* **Generation gathers once** (:func:`gathered`): every unit is all-gathered before sampling and
  kept so until it ends, instead of once per layer per generated token, so the whole model must
  fit on one device for that moment (as under DeepSpeed's ZeRO-3 with TRL's ``ds3_gather_for_generation``).
* **Checkpoints** are DCP's (``torch.distributed.checkpoint``): each process writes its own shards
  of the weights and the optimizer state, in parallel, into ``checkpoint-<step>/sharded/``, beside the
  main process's ``trainer_state.pt``, with the same atomic rename as every checkpoint here. DCP's save
  returns on the main process only once every process has reported its shards written, so the main
  process then lists them all, with their SHA-256, in the checkpoint's ``manifest.json``; a resume
  checks them before DCP loads them. A DCP checkpoint loads onto any number of processes. ``final/`` is assembled whole on the main
  process and is a plain ``from_pretrained`` directory.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import torch
import torch.distributed as torch_dist
import torch.distributed.checkpoint as dcp
from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict, get_state_dict, set_state_dict
from torch.distributed.device_mesh import init_device_mesh
from torch.distributed.fsdp import FSDPModule, fully_shard, register_fsdp_forward_method
from torch.distributed.tensor import DTensor

from grpo_lm.checkpoints import write_checkpoint
from grpo_lm.errors import ConfigError

SHARDED_DIR = "sharded"
"""The DCP directory inside a checkpoint written under FSDP2."""


def accelerate_fsdp() -> bool | None:
    """What accelerate's FSDP config asks for (``accelerate launch --use_fsdp`` or a config file with ``distributed_type: FSDP``),
    read from the environment it gives the processes: whether to reshard after forward, or None when it asks for no FSDP.

    Only what this module does is accepted; every other setting of that config is refused, so none is silently ignored.
    """
    env = os.environ
    if env.get("ACCELERATE_USE_FSDP", "false").lower() not in ("true", "1"):
        return None
    version = env.get("FSDP_VERSION", "1")
    if version != "2":
        raise ConfigError(f"fsdp_version: {version} in the accelerate config; this trainer runs FSDP2 (fully_shard): set fsdp_version: 2")
    refused = {"FSDP_OFFLOAD_PARAMS": ("false", "use no offload"), "FSDP_ACTIVATION_CHECKPOINTING": ("false", "use gradient_checkpointing"),
               "FSDP_CPU_RAM_EFFICIENT_LOADING": ("false", "every process loads the whole model before it is sharded")}
    for key, (allowed, why) in refused.items():
        if env.get(key, allowed).lower() != allowed:
            raise ConfigError(f"{key.lower()}: set in the accelerate config, which this trainer does not do ({why}); set it to false")
    policy = env.get("FSDP_AUTO_WRAP_POLICY", "TRANSFORMER_BASED_WRAP")
    if policy != "TRANSFORMER_BASED_WRAP":
        raise ConfigError(f"fsdp_auto_wrap_policy: {policy}; this trainer shards per decoder layer: set TRANSFORMER_BASED_WRAP")
    return env.get("FSDP_RESHARD_AFTER_FORWARD", "true").lower() in ("true", "1")


def sharding(fsdp: str | None) -> bool | None:
    """Whether the run is sharded, as reshard_after_forward (True under full_shard), or None: the config's ``fsdp``
    (already checked by GRPOConfig) or accelerate's FSDP config, which must not both be given.

    accelerate's DeepSpeed config is refused: FSDP2 is the sharded engine tested here, and DeepSpeed's path through this
    trainer never ran, so it is not offered.
    """
    if os.environ.get("ACCELERATE_USE_DEEPSPEED", "false").lower() in ("true", "1"):
        raise ConfigError("distributed_type: DEEPSPEED in the accelerate config is not supported; shard with FSDP2 instead "
                          "(fsdp: full_shard, see docs/scaling.md)")
    from_accelerate = accelerate_fsdp()
    if fsdp and from_accelerate is not None:
        raise ConfigError("fsdp: also set by the accelerate config (distributed_type: FSDP); give it in one place")
    if fsdp:
        return "full_shard" in fsdp.split()
    return from_accelerate


def decoder_layers(model: torch.nn.Module) -> list[torch.nn.Module]:
    """The modules that are each one FSDP unit: instances of the model's ``_no_split_modules`` classes (its decoder layers)."""
    names = set(getattr(model, "_no_split_modules", None) or [])
    layers = [m for m in model.modules() if type(m).__name__ in names]
    if not layers:
        raise ConfigError(f"fsdp: {type(model).__name__} names no decoder layer class (_no_split_modules), so it cannot be sharded per "
                          "layer; train it without fsdp")
    return layers


def shard(model: torch.nn.Module, device: torch.device, reshard_after_forward: bool) -> torch.nn.Module:
    """``model`` (moved to ``device``), sharded in place over every process: one unit per decoder layer, the rest the root.

    A single process with no process group gets a group of its own, so the sharded path is the same on 1 process.
    """
    if not torch_dist.is_initialized():
        backend = "nccl" if device.type == "cuda" else "gloo"
        torch_dist.init_process_group(backend, store=torch_dist.HashStore(), rank=0, world_size=1)
    mesh = init_device_mesh(device.type, (torch_dist.get_world_size(),))
    model.to(device)
    for layer in decoder_layers(model):
        fully_shard(layer, mesh=mesh, reshard_after_forward=reshard_after_forward)
    fully_shard(model, mesh=mesh, reshard_after_forward=reshard_after_forward)
    for unit in units(model):
        # The losses are normalised by the global batch: sum the shards' gradients. SUM is also the one reduction gloo has.
        unit.set_gradient_divide_factor(1.0)
        unit.set_force_sum_reduction_for_comms(True)
    model.grpo_lm_scoring = _call  # type: ignore[assignment]
    register_fsdp_forward_method(model, "grpo_lm_scoring")
    return model


def _call(fn: Callable[[], Any]) -> Any:
    return fn()


def units(model: torch.nn.Module) -> list[FSDPModule]:
    """Every FSDP unit of ``model``, the root first."""
    return [m for m in model.modules() if isinstance(m, FSDPModule)]


def scoring(model: torch.nn.Module, fn: Callable[[], Any]) -> Any:
    """``fn()`` run as the root's forward: the root's parameters are gathered for it and its backward, and the
    layers gather theirs in their own forwards, whichever of the model's functions ``fn`` calls."""
    return model.grpo_lm_scoring(fn)  # type: ignore[operator]


@contextlib.contextmanager
def gathered(model: torch.nn.Module, reshard_after_forward: bool) -> Iterator[torch.nn.Module]:
    """Within the block, every parameter whole on every process (one all-gather per unit), for generation (no gradients)."""
    root, *layers = units(model)
    for unit in layers:
        unit.set_reshard_after_forward(False, recurse=False)  # keep them gathered through generate's many forwards
    for unit in (root, *layers):
        unit.unshard()
    try:
        yield model
    finally:
        for unit in (root, *layers):
            unit.reshard()
        for unit in layers:
            unit.set_reshard_after_forward(reshard_after_forward, recurse=False)


def clip_grad_norm(params: list[torch.nn.Parameter], max_norm: float) -> float:
    """The global gradient norm of the sharded ``params`` (a collective), after clipping them to ``max_norm``."""
    norm = torch.nn.utils.clip_grad_norm_(params, max_norm)
    return float(norm.full_tensor() if isinstance(norm, DTensor) else norm)


def full_state_dict(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    """The whole model's weights on the main process, on CPU (an empty dict elsewhere); every process must call it.

    A tied parameter (an output head that is the input embedding) comes once, under its first name, as
    ``save_pretrained`` writes it for an unsharded model: the gathered copies no longer share storage to show it.
    """
    state = get_model_state_dict(model, options=StateDictOptions(full_state_dict=True, cpu_offload=True))
    first: dict[int, str] = {}
    for name, param in model.named_parameters(remove_duplicate=False):
        if first.setdefault(id(param), name) != name:
            state.pop(name, None)
    return state


def save_checkpoint(output_dir: Path, step: int, model: torch.nn.Module, optimizer: torch.optim.Optimizer, state: dict[str, Any],
                    keep: int, is_main: bool) -> Path:
    """Write ``checkpoint-<step>``: every process's shards of the weights and optimizer state through DCP, then, on the main
    process, ``trainer_state.pt`` (``state``: everything but those), the manifest of every file (all the shards included)
    and the atomic rename. Every process must call it."""
    staged = output_dir / f".checkpoint-{step}.{SHARDED_DIR}.tmp"  # a kill leaves it behind, never a checkpoint that looks whole
    if is_main:
        shutil.rmtree(staged, ignore_errors=True)
    torch_dist.barrier()
    model_state, optim_state = get_state_dict(model, optimizer)
    dcp.save({"model": model_state, "optimizer": optim_state}, checkpoint_id=staged)  # returns once every shard and the metadata are written
    path = output_dir / f"checkpoint-{step}"
    if is_main:
        path = write_checkpoint(output_dir, step, state, keep, write_files=lambda tmp: os.replace(staged, tmp / SHARDED_DIR))
    torch_dist.barrier()
    return path


def load_checkpoint(checkpoint: Path, model: torch.nn.Module, optimizer: torch.optim.Optimizer) -> None:
    """Load a :func:`save_checkpoint`'s weights and optimizer state into the sharded ``model`` and ``optimizer``, whatever the
    number of processes that wrote it. Every process must call it."""
    model_state, optim_state = get_state_dict(model, optimizer)
    state = {"model": model_state, "optimizer": optim_state}
    dcp.load(state, checkpoint_id=checkpoint / SHARDED_DIR)
    set_state_dict(model, optimizer, model_state_dict=state["model"], optim_state_dict=state["optimizer"])


def check_checkpoint_kind(checkpoint: Path, sharded: bool) -> None:
    """Refuse to resume a checkpoint written by the other engine: a sharded run needs DCP shards, a plain one ``model/``."""
    written_sharded = (checkpoint / SHARDED_DIR).is_dir()
    if written_sharded != sharded:
        how = "under fsdp (DCP shards)" if written_sharded else "without fsdp"
        raise ConfigError(f"resume: {checkpoint} was written {how}; resume it with the same fsdp setting")
