# Thesis §5.5.1, Figs. 5.24-5.30: the §5.3.1 policy buffer (PPO and the 21 RARL variants, trained as in
# thesis-hopper-morphology.yaml, 916 iterations each) evaluated under 0.5, 1.5 and 1.75
# times Earth's gravity, every 10th snapshot, 32 seeded episodes of 2048 steps. The thesis reuses the
# morphology experiment's buffer; here it is its own grid (the same runs, retrained; or submit the
# morphology grid with these targets added to evaluate both at once).
#   orch submit configs/thesis-hopper-gravity.yaml --dry-run
#   orch report thesis-hopper-gravity --best-on "hopper?gravity_scale=1.5"
name: thesis-hopper-gravity
description: >-
  §5.5.1 Hopper gravity: PPO vs RARL / SC-RARL / ACC-RARL with entropy bonuses and curricula,
  snapshots every 10 iterations under 0.5, 1.5 and 1.75 g.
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
  num_envs: 16
  horizon: 2048
  minibatch_size: 512                 # in all (Table 5.1's b): 32 per env, 64 Adam steps an epoch
  epochs: 10
  gamma: 0.99
  lam: 0.95
  reward_scale: 0.1                   # the critic learns rewards x 0.1 (ppo1's RewScale); returns stay the env's
  timesteps_counted: protagonist      # 916 iterations for every run, as thesis-hopper-morphology
  total_timesteps: 30_000_000
  snapshot_every: 10
variants:                             # the 22 runs of §5.3.1
  - {algorithm: ppo}
  - {algorithm: [rarl, sc-rarl, acc-rarl]}
  - {algorithm: [rarl, sc-rarl, acc-rarl], entropy_coef: 0.001}
  - {algorithm: [rarl, sc-rarl, acc-rarl], adversary_entropy_coef: 0.001}
  - {algorithm: [rarl, sc-rarl, acc-rarl], curriculum: last_t, curriculum_last_t: [10, 50]}
  - {algorithm: [rarl, sc-rarl, acc-rarl], curriculum: ps, chi: [0.3, 0.5]}
evaluate:
  episodes: 32
  steps_per_seed: 2048
  deterministic: true
  targets:
    - {set: hopper-gravity}           # 0.5, 1.5, 1.75 g
  groups:
    heavier: ["hopper?gravity_scale=1.5", "hopper?gravity_scale=1.75"]
  threshold: 2500
