"""The example accelerate configs (configs/accelerate/) pass accelerate's own launch-time checks.

No GPU here, so nothing is launched: each file goes through what ``accelerate launch`` does before
it starts processes (load, validate, build the processes' environment), and the FSDP
plugin a process would build is built from that environment.
"""

from __future__ import annotations

import os
from pathlib import Path
from unittest import mock

import pytest
from accelerate.commands.config.config_args import load_config_from_file
from accelerate.commands.launch import _validate_launch_command, launch_command_parser
from accelerate.utils import FullyShardedDataParallelPlugin, prepare_multi_gpu_env

from grpo_lm.lm.fsdp import accelerate_fsdp

CONFIGS = Path(__file__).parent.parent / "configs" / "accelerate"
EXPECTED = {  # file: (distributed_type, machines, processes in all)
    "ddp_multi_gpu.yaml": ("MULTI_GPU", 1, 8),
    "fsdp_multi_node.yaml": ("FSDP", 2, 16),
}


def test_every_config_is_listed():
    assert sorted(p.name for p in CONFIGS.glob("*.yaml")) == sorted(EXPECTED)


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_config_passes_accelerate_launch_checks(name):
    path = CONFIGS / name
    kind, machines, processes = EXPECTED[name]
    config = load_config_from_file(str(path))
    assert (config.distributed_type.value, config.num_machines, config.num_processes) == (kind, machines, processes)
    args = launch_command_parser().parse_args(["--config_file", str(path), "-m", "grpo_lm.cli", "train"])
    args, _, _ = _validate_launch_command(args)
    env = prepare_multi_gpu_env(args)
    with mock.patch.dict(os.environ, env, clear=True):
        if kind == "FSDP":
            plugin = FullyShardedDataParallelPlugin()
            assert plugin.fsdp_version == 2 and plugin.state_dict_type.name == "FULL_STATE_DICT"
            assert accelerate_fsdp() is True  # the trainer's reader takes it: fully_shard, resharding after forward
