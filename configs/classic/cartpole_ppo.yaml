# PPO on CartPole-v1 with the rl-baselines3-zoo hyperparameters (the Stable-Baselines3 anchor):
# 8 envs x 32 steps = batch 256 in one minibatch, 20 epochs, gamma 0.98, GAE lambda 0.8, lr 1e-3
# annealed, no entropy bonus, unclipped value loss. SB3 also anneals the clip range; this does not.
env_id: CartPole-v1
algo: ppo
num_envs: 8
num_steps: 32
num_minibatches: 1
num_iterations: 20
gamma: 0.98
gae_lambda: 0.8
learning_rate: 1.0e-3
ent_coef: 0.0
clip_vloss: false
total_timesteps: 100000
