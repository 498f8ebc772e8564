# thesis-hopper-source.yaml (Fig. 5.3) at laptop scale: the same four methods, readings and budget
# (80 iterations each: 163,840 protagonist steps), 4 envs x 512 steps, 4 episodes of 1000 steps.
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
  adversary_body: foot                # orch's default body
  adversary_max_force: 1.25           # the original RARL code's bound of 5 x rllab-adv's adv_fraction 0.25
  seed: 0
  clip: 0.3
  clip_schedule: constant
  lr: 3.0e-4
  lr_schedule: constant
  num_envs: 4
  horizon: 512
  minibatch_size: 512                 # in all, as the full grid (here 4 minibatches an epoch)
  epochs: 10
  gamma: 0.99
  lam: 0.95
  reward_scale: 0.1                   # the critic learns rewards x 0.1 (ppo1's RewScale); returns stay the env's
  timesteps_counted: protagonist      # as the full grid: 80 iterations for every run
  total_timesteps: 163_840
  snapshot_every: 16                  # 5 snapshots per run
evaluate:
  episodes: 4
  steps_per_seed: 1000
  deterministic: true
  targets: [hopper]
  threshold: 500
