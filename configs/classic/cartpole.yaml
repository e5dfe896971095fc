# GRPO on CartPole-v1: the classic-control preset (these are also the defaults of `grpo-lm classic`).
# 8 episodes per group from 8 environments, whole-episode discounted return, no critic.
env_id: CartPole-v1
algo: grpo
num_generations: 8
gamma: 0.99
learning_rate: 7.0e-4
num_iterations: 4
num_minibatches: 4
ent_coef: 0.01
total_timesteps: 150000
