# FSDP2 over 2 machines x 8 GPUs: parameters, gradients and optimizer state sharded per decoder layer.
# Run the same command on every machine, with machine_rank 0 and 1 and main_process_ip set to machine 0:
#   accelerate launch --config_file configs/accelerate/fsdp_multi_node.yaml --machine_rank 0 \
#     -m grpo_lm.cli train --config configs/addition.yaml --dtype bfloat16
# The trainer applies fully_shard itself (as the config key fsdp: full_shard does); checkpoints are DCP
# shards, so output_dir must be on a filesystem every machine shares. See docs/scaling.md. Never run: no GPU here.
compute_environment: LOCAL_MACHINE
distributed_type: FSDP
num_machines: 2
num_processes: 16   # in all, over the machines
machine_rank: 0
main_process_ip: 10.0.0.1
main_process_port: 29500
rdzv_backend: static
same_network: true
main_training_function: main
mixed_precision: 'no'
use_cpu: false
fsdp_config:
  fsdp_version: 2
  fsdp_auto_wrap_policy: TRANSFORMER_BASED_WRAP   # wraps the model's _no_split_modules (its decoder layer class)
  fsdp_reshard_after_forward: true
  fsdp_state_dict_type: FULL_STATE_DICT            # final/ is one plain checkpoint that from_pretrained loads
  fsdp_cpu_ram_efficient_loading: false
  fsdp_offload_params: false
  fsdp_activation_checkpointing: false             # use the trainer's gradient_checkpointing instead
