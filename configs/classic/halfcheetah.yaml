# GRPO on HalfCheetah-v5 (needs: pip install 'grpo-lm[mujoco]'). 1000-step episodes that never
# terminate; the study found gamma ~0.9 best here and gamma = 1 failing.
env_id: HalfCheetah-v5
algo: grpo
num_generations: 8
gamma: 0.9
normalize_observation: true
ent_coef: 0.0
learning_rate: 3.0e-4
total_timesteps: 1000000
