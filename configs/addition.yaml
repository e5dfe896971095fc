# The default preset, written out: `grpo-lm train` with no arguments runs exactly this (the built-in tasks' preset,
# grpo_lm.lm.tasks.BUILTIN_PRESET, over TRL's defaults; the same values apply to reversal, sorting and addition_chat).
# Built-in tiny model, warm-started to ~20% held-out accuracy, then GRPO with a 0/1 exact-match reward.
model_name_or_path: builtin:tiny
task: addition
num_generations: 8
prompts_per_step: 16
max_completion_length: 8
learning_rate: 1.0e-4
lr_scheduler_type: constant_with_warmup
warmup_steps: 10
max_steps: 800
loss_type: grpo
scale_rewards: group
beta: 0.0
use_bias_correction_kl: false
seed: 0
eval_strategy: steps
eval_steps: 100        # greedy on num_eval_prompts held-out prompts (default 500), and before and after
logging_steps: 1
save_steps: 200
save_total_limit: 2
