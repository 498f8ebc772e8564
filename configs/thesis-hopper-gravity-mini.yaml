# thesis-hopper-gravity.yaml (Figs. 5.24-5.30) at laptop scale: the same 22 runs as
# thesis-hopper-morphology-mini.yaml (40 iterations and 5 snapshots per run), evaluated under 0.5,
# 1.5 and 1.75 g with 4 episodes of 1000 steps. It CAN show the
# buffer plots per gravity and the best-iterations table; it CANNOT show which method is best
# (policies that barely hop, one seed, 4 episodes).
#   orch submit configs/thesis-hopper-gravity-mini.yaml --wait
name: thesis-hopper-gravity-mini
description: >-
  §5.5.1 Hopper gravity at laptop scale: the 22 runs of thesis-hopper-morphology-mini under 0.5, 1.5
  and 1.75 g; a smoke test of the comparison, not a reproduction.
source: hopper
train:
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
  timesteps_counted: protagonist      # as the full grid: 40 iterations for every run
  total_timesteps: 81_920
  snapshot_every: 8
variants:
  - {algorithm: ppo}
  - {algorithm: [rarl, sc-rarl, acc-rarl]}
  - {algorithm: [rarl, sc-rarl, acc-rarl], entropy_coef: 0.001}
  - {algorithm: [rarl, sc-rarl, acc-rarl], adversary_entropy_coef: 0.001}
  - {algorithm: [rarl, sc-rarl, acc-rarl], curriculum: last_t, curriculum_last_t: [5, 20]}
  - {algorithm: [rarl, sc-rarl, acc-rarl], curriculum: ps, chi: [0.3, 0.5]}
evaluate:
  episodes: 4
  steps_per_seed: 1000
  deterministic: true
  targets:
    - {set: hopper-gravity}
  groups:
    heavier: ["hopper?gravity_scale=1.5", "hopper?gravity_scale=1.75"]
  threshold: 500
