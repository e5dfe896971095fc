# A multi-turn task where feedback matters: guess a hidden number in lo-hi, told higher; or lower; after each guess.
# Reward 1 - (turn - 1) / 6 when solved, so fewer turns earn more (docs/environments.md).
# The warm start goes on to 0.45 held-out solved (not the default 0.2), so that the model follows the feedback before RL,
# and the KL term (beta 0.04, DeepSeekMath's) holds the policy near it: without it, the entropy collapsed after about
# 150 steps and the solved rate with it, at learning rates 1e-4 and 5e-5 (measured in docs/environments.md).
model_name_or_path: builtin:tiny
task: guess_number
max_turns: 6
max_completion_length: 4
max_transcript_length: 72
warmstart_target_accuracy: 0.45
num_generations: 8
prompts_per_step: 16
learning_rate: 1.0e-4
beta: 0.04
max_steps: 200
seed: 0
