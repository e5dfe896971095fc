# A multi-turn task where feedback matters: guess a hidden number in lo-hi, told higher; or lower; after each guess.
# Reward 1 - (turn - 1) / 6 when solved, so fewer turns earn more (docs/environments.md).
model_name_or_path: builtin:tiny
task: guess_number
max_turns: 6
max_completion_length: 4
max_transcript_length: 72
num_generations: 8
prompts_per_step: 16
learning_rate: 1.0e-4
max_steps: 100
beta: 0.0
seed: 0
