# The reference Hopper result: PPO and ACC-RARL at the thesis's full scale (16 envs x 1.875M steps =
# 30M env steps, clip 0.3, lr 3e-4, batch 512 per env, constant schedules), every 10th-iteration
# snapshot evaluated on the source and on torso masses 1..8 with 32 seeded streams of 2048 steps.
# 60M training and 81M evaluation env steps (PPO 92 snapshots x 9 envs, ACC-RARL 46): about 1 h 45 min
# on 2 cores with nothing else running, at the training and evaluation rates BENCHMARKS.md records.
#   orch submit configs/reference-hopper.yaml
#   orch report reference-hopper --x steps
#   orch report reference-hopper --config acc-rarl --iterations 150,170
name: reference-hopper
description: >-
  Hopper PPO and ACC-RARL at 30M env steps each, every 10th snapshot on the source and torso masses 1-8.
source: hopper
train:
  algorithm: [ppo, acc-rarl]
  iterations_pro: 1
  iterations_adv: 1
  adversary_max_force: null           # the env's default: 5 N on the foot (docs/envs.md)
  seed: 0
  clip: 0.3
  clip_schedule: constant
  lr: 3.0e-4
  lr_schedule: constant
  num_envs: 16
  horizon: 2048
  batch_size: 512                     # per env: minibatches of 8,192, 4 per epoch
  epochs: 10
  gamma: 0.99
  lam: 0.95
  total_timesteps: 30_000_000         # PPO 916 iterations; ACC-RARL 458 of two rollouts each
  snapshot_every: 10
evaluate:
  episodes: 32                        # seeds 0..31
  steps_per_seed: 2048
  deterministic: true
  targets:
    - hopper
    - {set: hopper-torso-mass}        # torso mass 1..8 (the source's is 3.67)
  groups:
    lighter: ["hopper?torso_mass=1", "hopper?torso_mass=2", "hopper?torso_mass=3"]
    heavier: ["hopper?torso_mass=4", "hopper?torso_mass=5", "hopper?torso_mass=6", "hopper?torso_mass=7",
              "hopper?torso_mass=8"]
  threshold: 2500
