# thesis-hopper-source.yaml (Fig. 5.3) at laptop scale: the same four methods and equal budgets, 4 envs
# x 512 steps, 327,680 env steps per run (PPO 160 iterations, RARL 80), 4 episodes of 1000 steps.
# It CAN show the four learning curves side by side and that RARL's protagonist, trained against an
# adversary, collects less source return per env step early on; it CANNOT show the thesis's
# asymptotes (>3000 after 30M steps) or anything about transfer (no target but the source).
#   orch submit configs/thesis-hopper-source-mini.yaml --wait
name: thesis-hopper-source-mini
description: >-
  §5.2 Fig. 5.3 at laptop scale: PPO vs RARL, SC-RARL and ACC-RARL on the standard Hopper, 327,680
  env steps each; a smoke test of the comparison, not a reproduction.
source: hopper
train:
  algorithm: [ppo, rarl, sc-rarl, acc-rarl]
  iterations_pro: 1
  iterations_adv: 1
  adversary_max_force: null
  seed: 0
  clip: 0.3
  clip_schedule: constant
  lr: 3.0e-4
  lr_schedule: constant
  num_envs: 4
  horizon: 512
  batch_size: 128                     # per env: 4 minibatches per epoch, as the full grid
  epochs: 10
  gamma: 0.99
  lam: 0.95
  total_timesteps: 327_680
  snapshot_every: 16                  # PPO 10 snapshots, RARL 5
evaluate:
  episodes: 4
  steps_per_seed: 1000
  deterministic: true
  targets: [hopper]
  threshold: 500
