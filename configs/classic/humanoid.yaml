# GRPO on Humanoid-v5 (needs: pip install 'grpo-lm[mujoco]'). Episodes end when the torso falls.
env_id: Humanoid-v5
algo: grpo
num_generations: 8
gamma: 0.99
normalize_observation: true
ent_coef: 0.0
learning_rate: 3.0e-4
total_timesteps: 1000000
