# Thesis §5.2, Fig. 5.3: learning curves of PPO and RARL / SC-RARL / ACC-RARL on the standard Hopper,
# each over a total of 30M env steps (the equal-budget reading, docs/thesis.md), the §5.2 Hopper
# optimum (clip 0.3, lr 3e-4, batch 512 per env), 16 envs x 2048 steps. Evaluated on the source env
# only: the training curves and the source-return curve of every 10th snapshot.
#   orch submit configs/thesis-hopper-source.yaml --dry-run
#   orch report thesis-hopper-source --x steps                # Fig. 5.3 over env steps
name: thesis-hopper-source
description: >-
  §5.2 Fig. 5.3: PPO vs RARL, SC-RARL and ACC-RARL learning curves on the standard Hopper (30M env
  steps each).
source: hopper
train:
  algorithm: [ppo, rarl, sc-rarl, acc-rarl]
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
  batch_size: 512
  epochs: 10
  gamma: 0.99
  lam: 0.95
  total_timesteps: 30_000_000         # PPO 916 iterations, RARL 458 (two rollouts each)
  snapshot_every: 10
evaluate:
  episodes: 32                        # seeds 0..31
  steps_per_seed: 2048
  deterministic: true
  targets: [hopper]
  threshold: 2500                     # "between 2000 and 2500" is satisfactory (§5.3.1)
