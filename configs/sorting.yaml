# Graded partial credit: sort 4-6 digits, rewarded per character in the right place (char_credit).
# This is the ordinal-reward setting in which plain GRPO can push up wrong answers (see CoRPO).
task: sorting
reward_funcs: [char_credit]
max_completion_length: 8
learning_rate: 1.0e-4
max_steps: 800
