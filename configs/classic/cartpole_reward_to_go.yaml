# GRPO on CartPole-v1 with per-step credit: the fastest GRPO preset here (see the README's classic-control section).
# Each step's discounted return from that step on is normalised against the same time step of the
# group's other episodes still running then, so the group mean becomes a per-time-step baseline.
# Tuned on seeds 100-109, 200-209 and 300-309; the benchmark runs seeds 0-9.
env_id: CartPole-v1
algo: grpo
return_type: reward_to_go
num_generations: 8
gamma: 0.99
learning_rate: 1.5e-3
num_iterations: 20
num_minibatches: 4
ent_coef: 0.01
total_timesteps: 150000
