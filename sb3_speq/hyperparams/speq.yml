# SPEQ hyperparameters in RL Baselines3 Zoo format (``rl_zoo3 train --algo speq --env ENV``).
#
# The paper's four environments (Hopper, Walker2d, Ant, Humanoid) use the paper's settings:
# 300k env steps, F = stabilization_freq = 10,000, N = stabilization_steps = 75,000, 5,000 random
# start steps (the paper: F is twice the initial exploration), batch 256, lr 3e-4, gamma 0.99,
# tau 0.005, 2x256 networks, buffer 1e6 (SB3 defaults that equal the authors' values are not repeated).
# Target entropy: the MBPO values the authors' code uses (Hopper -1, Walker2d -3, Ant -4, Humanoid -2).
# Dropout rate: DroQ's per-environment table (Hopper 1e-4, Walker2d 5e-3, Ant 1e-2, Humanoid 1e-1),
# which the authors' later code also uses except Hopper (1e-3 there).
# The other entries are this package's choices, each tried for a short run (see docs/zoo.md).

Hopper-v5: &mujoco-paper
  n_timesteps: !!float 3e5
  policy: 'MlpPolicy'
  learning_starts: 5000
  stabilization_freq: 10000
  stabilization_steps: 75000
  target_entropy: -1.0
  policy_kwargs: "dict(dropout_rate=1e-4)"

Walker2d-v5:
  <<: *mujoco-paper
  target_entropy: -3.0
  policy_kwargs: "dict(dropout_rate=5e-3)"

Ant-v5:
  <<: *mujoco-paper
  target_entropy: -4.0
  policy_kwargs: "dict(dropout_rate=1e-2)"

Humanoid-v5:
  <<: *mujoco-paper
  target_entropy: -2.0
  policy_kwargs: "dict(dropout_rate=1e-1)"

# Not in the paper: same settings, SB3's default target entropy (-action dim), DroQ's mid dropout rate.
HalfCheetah-v5:
  <<: *mujoco-paper
  target_entropy: auto
  policy_kwargs: "dict(dropout_rate=1e-2)"

Swimmer-v5:
  <<: *mujoco-paper
  target_entropy: auto
  gamma: 0.9999  # RL Zoo's SAC setting for Swimmer: the reward is only reachable with a long horizon
  policy_kwargs: "dict(dropout_rate=1e-2)"

# Easy tasks: shorter runs, phases scaled with the budget (N/F = 7.5 as in the paper).
InvertedPendulum-v5: &small
  n_timesteps: !!float 2e4
  policy: 'MlpPolicy'
  learning_starts: 1000
  stabilization_freq: 2000
  stabilization_steps: 15000
  policy_kwargs: "dict(dropout_rate=1e-2)"

InvertedDoublePendulum-v5:
  <<: *small
  n_timesteps: !!float 5e4

Pendulum-v1:
  n_timesteps: 6000
  policy: 'MlpPolicy'
  learning_starts: 500
  stabilization_freq: 500
  stabilization_steps: 1500
  policy_kwargs: "dict(net_arch=[64, 64], dropout_rate=1e-2)"

MountainCarContinuous-v0:
  # exploration-bound: RL Zoo's SAC entry uses gSDE; phases use the reference update with gSDE
  n_timesteps: !!float 5e4
  policy: 'MlpPolicy'
  learning_starts: 0
  use_sde: True
  stabilization_freq: 5000
  stabilization_steps: 10000
  policy_kwargs: "dict(log_std_init=-3.67, net_arch=[64, 64], dropout_rate=1e-2)"

default:
  n_timesteps: !!float 1e5
  policy: 'MlpPolicy'
  learning_starts: 5000
  stabilization_freq: 10000
  stabilization_steps: 75000
