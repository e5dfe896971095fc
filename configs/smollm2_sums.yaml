# A real pretrained model: SmolLM2-135M-Instruct (run `grpo-lm fetch smollm2` once) learns to answer
# "What is 3 + 4? Reply with the number only." with the number alone; greedy, it starts with "3 + 4 = 7".
# Rewards: numeric_match (the reply's first number is the sum) plus format_regex (the reply is a number
# and nothing else). Held-out accuracy is strict: the whole reply must be the sum. The command-line
# counterpart of scripts/smollm2_example.py (the same rewards and settings; the task's own split).
model_name_or_path: smollm2
task: sums_chat
reward_funcs: [numeric_match, format_regex]
reward_kwargs: {format_regex: {pattern: '\s*-?\d+\s*', full_match: true}}
per_device_train_batch_size: 32   # completions per step: 4 prompts x 8 generations
num_generations: 8
max_completion_length: 16
learning_rate: 1.0e-5
lr_scheduler_type: constant
warmup_steps: 0
loss_type: dapo
seed: 0
max_steps: 50
eval_strategy: steps
eval_steps: 25
num_eval_prompts: 100
logging_steps: 5
save_steps: 25
