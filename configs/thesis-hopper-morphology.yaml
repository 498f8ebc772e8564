# Thesis §5.3.1: PPO and the RARL family on Hopper, every 10th-iteration snapshot evaluated on torso
# masses 1..8: Figs. 5.4-5.14 (buffer plots), Table 5.3 (chosen iterations x every target), and the
# policy buffer §5.5.1 reuses (thesis-hopper-gravity). docs/thesis.md: costs and how our envs differ;
# docs/rarl.md: what each key means.
#   orch submit configs/thesis-hopper-morphology.yaml --dry-run
#   orch report thesis-hopper-morphology --config "acc-rarl" --iterations 150,170    # Table 5.3
#
# The thesis's 22 runs: PPO, and for each critic structure (RARL, SC-RARL, ACC-RARL) seven variants:
# plain, an entropy bonus (0.001) on the protagonist or on the adversary, last-T curricula (T = 10, 50;
# the thesis does not give its T) and PS-Curricula (chi = 0.3, 0.5). `variants` makes that union.
name: thesis-hopper-morphology
description: >-
  §5.3.1 Hopper morphology: PPO vs RARL / SC-RARL / ACC-RARL with entropy bonuses and adversary
  curricula; snapshots every 10 iterations on torso masses 1-8.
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
  num_envs: 16
  horizon: 2048
  minibatch_size: 512                 # in all (Table 5.1's b): 32 per env, 64 Adam steps an epoch
  epochs: 10
  gamma: 0.99
  lam: 0.95
  reward_scale: 0.1                   # the critic learns rewards x 0.1 (ppo1's RewScale); returns stay the env's
  # The thesis's budget, "1.875M timesteps from each of 16 processes" for the protagonist of every run:
  # 916 iterations each (PPO's of 32,768 steps; the RARL family's of a protagonist and an adversary
  # rollout, 65,536), as its "2002 different policies" (22 runs x 91 snapshots) and its discussion of
  # RARL's 800th iteration say. Equal env steps instead: timesteps_counted: all (docs/thesis.md).
  timesteps_counted: protagonist
  total_timesteps: 30_000_000
  snapshot_every: 10
variants:                             # the grid is the union of these sub-grids (22 runs)
  - {algorithm: ppo}                                                     # 916 iterations
  - {algorithm: [rarl, sc-rarl, acc-rarl]}                               # plain
  - {algorithm: [rarl, sc-rarl, acc-rarl], entropy_coef: 0.001}          # entropy bonus: protagonist
  - {algorithm: [rarl, sc-rarl, acc-rarl], adversary_entropy_coef: 0.001}  # entropy bonus: adversary
  - {algorithm: [rarl, sc-rarl, acc-rarl], curriculum: last_t, curriculum_last_t: [10, 50]}
  - {algorithm: [rarl, sc-rarl, acc-rarl], curriculum: ps, chi: [0.3, 0.5]}
evaluate:
  episodes: 32                        # seeds 0..31
  steps_per_seed: 2048
  deterministic: true
  targets:
    - {set: hopper-torso-mass}        # torso mass 1..8 (source: 3.67 in Hopper-v5)
  groups:                             # as the thesis groups them: lighter or heavier than the source
    lighter: ["hopper?torso_mass=1", "hopper?torso_mass=2", "hopper?torso_mass=3"]
    heavier: ["hopper?torso_mass=4", "hopper?torso_mass=5", "hopper?torso_mass=6", "hopper?torso_mass=7",
              "hopper?torso_mass=8"]
    hardest: ["hopper?torso_mass=6", "hopper?torso_mass=7", "hopper?torso_mass=8"]   # §5.3.1's [6-8]
  threshold: 2500
