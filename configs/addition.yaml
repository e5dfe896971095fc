# The default preset, written out: `grpo-lm train` with no arguments runs exactly this.
# Built-in tiny model, warm-started to ~20% held-out accuracy, then GRPO with a 0/1 exact-match reward.
model_name_or_path: builtin:tiny
task: addition
num_generations: 8
prompts_per_step: 16
max_completion_length: 8
learning_rate: 1.0e-4
max_steps: 800
loss_type: grpo
scale_rewards: group
beta: 0.0
seed: 0
