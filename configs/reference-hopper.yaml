# The reference Hopper result: PPO and ACC-RARL at the thesis's full scale (16 envs x 2048 steps, clip
# 0.3, lr 3e-4, constant schedules) with the readings that reproduce its source-task learning
# (docs/thesis.md, "The thesis's readings"): Table 5.1's minibatch of 512 read as the minibatch in all
# (32 per env), rewards scaled by 0.1 for the critic as Baselines' 16-process ppo1 scripts do, and the
# thesis's budget of 1.875M protagonist steps per env: 916 iterations for both algorithms (ACC-RARL's
# adversary rollouts come on top). Every 10th-iteration snapshot is evaluated on the source and on torso
# masses 1..8 with 32 seeded streams of 2048 steps (v5's 1000-step time limit).
#   orch submit configs/reference-hopper.yaml
#   orch report reference-hopper --x steps
#   orch report reference-hopper --config acc-rarl --iterations 150,170    # Table 5.3
name: reference-hopper
description: >-
  Hopper PPO and ACC-RARL at the thesis's scale and budget (916 iterations each), every 10th snapshot
  on the source and torso masses 1-8.
source: hopper
train:
  algorithm: [ppo, acc-rarl]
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
  timesteps_counted: protagonist      # 30M protagonist steps: 916 iterations for PPO and for ACC-RARL
  total_timesteps: 30_000_000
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
