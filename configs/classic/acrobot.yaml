# GRPO on Acrobot-v1 (episodes end at the goal or after 500 steps; reward -1 per step).
env_id: Acrobot-v1
algo: grpo
num_generations: 8
gamma: 0.99
total_timesteps: 200000
