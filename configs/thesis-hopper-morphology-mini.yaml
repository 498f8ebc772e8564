# The §5.3.1 comparison of thesis-hopper-morphology.yaml (same 22 runs, targets, groups, readings and
# budget reading: 40 iterations for every run) scaled down to about 20 minutes on a 2-core machine:
# the layout of Figs. 5.4-5.14 and Table 5.3, not their numbers. It CAN show that every variant runs end to end and
# how the report reads; it CANNOT show which method transfers best (5 snapshots of 40 RARL
# iterations, 4 episodes, one seed: policies that barely hop). More: docs/rarl.md, docs/thesis.md.
#   orch submit configs/thesis-hopper-morphology-mini.yaml --wait
name: thesis-hopper-morphology-mini
description: >-
  §5.3.1 Hopper morphology at laptop scale: the grid of thesis-hopper-morphology with 4 envs x 512
  steps and 40 iterations per run; a smoke test of the comparison, not a reproduction.
source: hopper
train:
  iterations_pro: 1                   # Fig. 3.7, as the original RARL code
  iterations_adv: 1
  adversary_body: foot                # orch's default body
  adversary_max_force: 1.25           # the original RARL code's bound of 5 x rllab-adv's adv_fraction 0.25
  seed: 0
  clip: 0.3                           # §5.2: best on the Hopper source task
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
  snapshot_every: 8                   # 5 snapshots per run
variants:                             # the grid is the union of these sub-grids (22 runs)
  - {algorithm: ppo}                                                      # 40 iterations
  - {algorithm: [rarl, sc-rarl, acc-rarl]}                               # plain
  - {algorithm: [rarl, sc-rarl, acc-rarl], entropy_coef: 0.001}          # entropy bonus: protagonist
  - {algorithm: [rarl, sc-rarl, acc-rarl], adversary_entropy_coef: 0.001}  # entropy bonus: adversary
  - {algorithm: [rarl, sc-rarl, acc-rarl], curriculum: last_t, curriculum_last_t: [5, 20]}
  - {algorithm: [rarl, sc-rarl, acc-rarl], curriculum: ps, chi: [0.3, 0.5]}
evaluate:
  episodes: 4                         # seeds 0..3
  steps_per_seed: 1000                # one Hopper time limit
  deterministic: true
  targets:
    - {set: hopper-torso-mass}        # torso mass 1..8 (source: 3.67 in Hopper-v5)
  groups:                             # as the thesis groups them: lighter or heavier than the source
    lighter: ["hopper?torso_mass=1", "hopper?torso_mass=2", "hopper?torso_mass=3"]
    heavier: ["hopper?torso_mass=4", "hopper?torso_mass=5", "hopper?torso_mass=6", "hopper?torso_mass=7",
              "hopper?torso_mass=8"]
    hardest: ["hopper?torso_mass=6", "hopper?torso_mass=7", "hopper?torso_mass=8"]
  threshold: 500                      # what 164k-step Hopper policies can reach
