# Code execution on the built-in tiny model: "f(0)=1 f(1)=3 f(x)=" answered with a Python expression in x ("2*x+1"),
# run in a sandboxed process per completion against 7 test points; the reward is the fraction passed (code_tests,
# reward_fns/code_execution.py; its sandbox and threat model: docs/failures.md). 200 held-out lines, none trained on.
# The preset's values written out: `grpo-lm train --task code` runs exactly this.
model_name_or_path: builtin:tiny
task: code
reward_funcs: [code_tests]
num_generations: 8
prompts_per_step: 16
max_completion_length: 8
learning_rate: 1.0e-4
max_steps: 100
beta: 0.0
seed: 0
