# Thesis §5.3.1: PPO and the RARL family on Hopper, every 10th-iteration snapshot evaluated on torso
# masses 1..8. See docs/rarl.md for what each key means and how this grid relates to the thesis's.
#   orch submit configs/thesis-hopper-morphology.yaml --dry-run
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
  adversary_max_force: null           # the env's default: 5 N on the foot (docs/envs.md)
  seed: 0
  clip: 0.3                           # §5.2: best on the Hopper source task
  clip_schedule: constant
  lr: 3.0e-4
  lr_schedule: constant
  num_envs: 16
  horizon: 2048
  batch_size: 512                     # per env, as ppo1's optim_batchsize per MPI process
  epochs: 10
  gamma: 0.99
  lam: 0.95
  # An RARL iteration is a protagonist and an adversary rollout (65,536 env steps): 60M env steps give
  # the thesis's ~916 iterations (1.875M protagonist steps per env x 16 envs). PPO's variant gets 30M.
  total_timesteps: 60_000_000
  snapshot_every: 10
variants:                             # the grid is the union of these sub-grids (22 runs)
  - {algorithm: ppo, total_timesteps: 30_000_000}                        # 916 iterations, as RARL's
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
  groups:
    easy: ["hopper?torso_mass=1", "hopper?torso_mass=2", "hopper?torso_mass=3", "hopper?torso_mass=4",
           "hopper?torso_mass=5"]
    heavy: ["hopper?torso_mass=6", "hopper?torso_mass=7", "hopper?torso_mass=8"]
  threshold: 2500
