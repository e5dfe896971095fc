"""What a multi-process launcher (``torchrun``, ``accelerate launch``) asks of a run: one process group, or one clear error.

A launcher starts N copies of the command and tells each its place through the environment
(``WORLD_SIZE``, ``RANK``, ``LOCAL_RANK``, ``LOCAL_WORLD_SIZE``). The copies form one group only if
the program asks for a backend that the machine has. accelerate picks the backend from its
``cpu`` flag: without it, on a machine without a GPU it finds no backend and quietly makes each
copy a run of its own, so N processes would each train the whole run and write into one
directory. :func:`process_state` chooses the flag from the launch and the machine (gloo on CPU
processes, NCCL on CUDA, whatever ``device`` says) and checks that the group formed, before
anything is written. Commands that have no multi-process form (``eval``, ``generate``,
``classic``) refuse a multi-process launch with :func:`require_single_process`.
"""

from __future__ import annotations

import os
from typing import Any

from grpo_lm.errors import ConfigError

SIZE_VARIABLES = ("WORLD_SIZE", "PMI_SIZE", "OMPI_COMM_WORLD_SIZE", "MV2_COMM_WORLD_SIZE")
"""Where launchers put the number of processes: torchrun and accelerate's, then MPI's (those accelerate reads, in its order)."""


def launched_processes() -> int:
    """How many processes the launcher started (1 when run directly)."""
    return next((int(os.environ[k]) for k in SIZE_VARIABLES if k in os.environ), 1)


def _accelerate_started_one_of_several() -> bool:
    """Whether ``accelerate launch --num_processes N`` (N > 1) ran this one process alone.

    Without ``--multi_gpu``, on a machine with fewer than two GPUs, accelerate takes its simple launcher,
    which starts a single process. It still sets the rendezvous address (``MASTER_ADDR``) for the
    N it was asked for, and no process count: that combination is the sign.
    """
    return "ACCELERATE_USE_CPU" in os.environ and "MASTER_ADDR" in os.environ and not any(k in os.environ for k in SIZE_VARIABLES)


def require_single_process(command: str) -> None:
    """Refuse a multi-process launch of a command that runs in one process, before it writes anything."""
    n = launched_processes()
    if n > 1:
        raise ConfigError(f"WORLD_SIZE: {command} runs in one process, but the launcher started {n}; "
                          f"run it without torchrun or accelerate launch")


def process_state(device: str) -> tuple[Any, bool]:
    """accelerate's process state for ``device`` (auto, cpu, cuda) under this launch, and whether it runs on CPU.

    With several processes the group is formed on the device the processes run on: NCCL on CUDA when
    ``device`` allows it and there is a GPU per local process, else gloo on CPU. ``device: cuda``
    without a GPU, or a group that did not form, is a one-line ConfigError.
    """
    import torch
    from accelerate import PartialState

    has_cuda = torch.cuda.is_available()
    if device == "cuda" and not has_cuda:
        raise ConfigError("device: cuda, but torch sees no CUDA GPU on this machine; set device auto or cpu")
    n = launched_processes()
    if _accelerate_started_one_of_several():
        raise ConfigError("--num_processes: accelerate launch started 1 process, not the several asked (without a GPU each, "
                          "its launcher needs --multi_gpu, which starts them through torchrun); add --multi_gpu, or launch with torchrun "
                          "(to run one process, unset MASTER_ADDR)")
    # One process on a machine without CUDA keeps accelerate's own choice (the CPU, or Apple's MPS under auto).
    cpu = device == "cpu" or (n > 1 and not has_cuda)
    if n > 1 and not cpu:
        local = int(os.environ.get("LOCAL_WORLD_SIZE", n))
        if local > torch.cuda.device_count():
            raise ConfigError(f"LOCAL_WORLD_SIZE: {local} processes on this machine but {torch.cuda.device_count()} CUDA GPU(s); "
                              f"launch at most one process per GPU (--nproc_per_node {torch.cuda.device_count()}), or set device cpu")
    try:
        state = PartialState(cpu=cpu)
    except (ValueError, RuntimeError) as exc:  # the rendezvous: a launcher's variables missing, or its peers unreachable
        raise ConfigError(f"WORLD_SIZE: {n} processes were launched but the process group did not form "
                          f"({str(exc).splitlines()[0]}); start them with torchrun or accelerate launch") from exc
    if state.num_processes != n:
        raise ConfigError(f"WORLD_SIZE: the launcher started {n} processes but they formed a group of {state.num_processes} "
                          f"({state.distributed_type.value}); launch with torchrun or accelerate launch on one backend, or run one process")
    return state, cpu
