# SPEQ's phases on sb3-contrib's CrossQ in RL Baselines3 Zoo format (``rl_zoo3 train --algo speq_crossq --env ENV``).
#
# CrossQ with sb3-contrib's defaults (lr 1e-3, Adam betas (0.5, 0.999), policy delay 3, BatchRenorm critics, no
# target networks, SB3's target entropy -action dim) at critic width 256, as this package's ``crossq_small``
# preset, plus SPEQ's phases at the paper's settings: F = 10,000, N = 75,000, 5,000 random start steps.
# Not in either paper (docs/speq_crossq.md).

Hopper-v5: &mujoco
  n_timesteps: !!float 3e5
  policy: 'MlpPolicy'
  learning_starts: 5000
  stabilization_freq: 10000
  stabilization_steps: 75000
  policy_kwargs: "dict(net_arch=dict(pi=[256, 256], qf=[256, 256]))"

Walker2d-v5:
  <<: *mujoco

Ant-v5:
  <<: *mujoco

Humanoid-v5:
  <<: *mujoco

Pendulum-v1:
  n_timesteps: 20000
  policy: 'MlpPolicy'
  learning_starts: 1000
  stabilization_freq: 2000
  stabilization_steps: 2000
  policy_kwargs: "dict(net_arch=dict(pi=[64, 64], qf=[256, 256]))"
