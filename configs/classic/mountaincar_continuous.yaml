# GRPO on MountainCarContinuous-v0 (999-step episodes, Gaussian policy, reward +100 at the goal
# minus the squared action), with running observation normalisation.
env_id: MountainCarContinuous-v0
algo: grpo
num_generations: 8
gamma: 0.99
normalize_observation: true
ent_coef: 0.0
total_timesteps: 300000
