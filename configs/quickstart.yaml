# A tiny grid that runs end to end in a couple of minutes on a laptop:
#   orch submit configs/quickstart.yaml --wait
name: quickstart
description: PPO with strict (0.01) and usual (0.2) clipping on Hopper, three Hopper targets.
source: hopper
train:
  algorithm: ppo
  clip: [0.01, 0.2]          # a list is a grid axis: two runs
  seed: 0
  lr: 3.0e-4
  num_envs: 4
  horizon: 512               # steps per env per iteration
  batch_size: 64             # per env
  epochs: 10
  total_timesteps: 10240     # 5 iterations of 4 x 512 steps
  snapshot_every: 1          # a snapshot every iteration
evaluate:
  episodes: 4                # seeds 0..3
  steps_per_seed: 1000
  targets:
    - hopper
    - {env: hopper, torso_mass: 6}
    - {env: hopper, gravity_scale: 1.5}
  groups:
    perturbed: ["hopper?torso_mass=6", "hopper?gravity_scale=1.5"]
  threshold: 200
