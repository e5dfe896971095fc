# String reversal with the KL-regularised recipe of DeepSeekMath (beta 0.04) and two updates per batch.
task: reversal
max_completion_length: 8
beta: 0.04
num_iterations: 2
learning_rate: 1.0e-4
max_steps: 1600         # optimizer steps: 800 generation rounds of 2 (num_iterations)
eval_steps: 200
save_steps: 400
