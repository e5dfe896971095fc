# Tool use on the built-in tiny model: 3-4 digit sums with an add tool, <tool>add(a,b)</tool> -> [sum] -> answer.
# The warm start sees a third of its rows as tool-use demonstrations; RL rewards the right final answer (docs/environments.md).
model_name_or_path: builtin:tiny
task: tool_addition
max_turns: 3
max_completion_length: 32
max_transcript_length: 96
num_generations: 8
prompts_per_step: 16
learning_rate: 1.0e-4
max_steps: 100
warmstart_learning_rate: 3.0e-4
beta: 0.0
seed: 0
