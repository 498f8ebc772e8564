# Thesis §5.3.1: PPO and the RARL family on Hopper, every 10th-iteration snapshot evaluated on torso
# masses 1..8. See docs/rarl.md for what each key means and how this grid relates to the thesis's.
#   orch submit configs/thesis-hopper-morphology.yaml --dry-run
#
# A grid is a Cartesian product, so this is the factorial design
#   critic structure (3) x protagonist entropy (2) x adversary entropy (2) x curriculum (3)  = 36 RARL runs
#   + PPO with and without the protagonist entropy bonus                                     =  2 PPO runs
# which contains five of the thesis's seven variants per critic structure (plain, entropy on the
# protagonist, entropy on the adversary, last-T curriculum, PS-Curriculum chi = 0.3). For the other two
# (PS-Curriculum chi = 0.5, a second T) submit a copy with `curriculum: [ps]` and `chi: 0.5` (or
# `curriculum: [last_t]` and another `curriculum_last_t`) under another name.
name: thesis-hopper-morphology
description: >-
  §5.3.1 Hopper morphology: PPO vs RARL / SC-RARL / ACC-RARL with entropy bonuses and adversary
  curricula; snapshots every 10 iterations on torso masses 1-8.
source: hopper
train:
  algorithm: [ppo, rarl, sc-rarl, acc-rarl]
  entropy_coef: [0.0, 0.001]          # protagonist's entropy bonus (thesis: 0.001 when used)
  adversary_entropy_coef: [0.0, 0.001]  # adversary's (RARL family only; PPO runs ignore it)
  curriculum: [none, last_t, ps]
  curriculum_last_t: 10
  chi: 0.3                            # the PS-Curriculum the thesis plots (Fig. 5.14)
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
  # The thesis's ~916 iterations for every method (1.875M protagonist steps per env x 16 envs).
  # An RARL iteration is a protagonist and an adversary rollout (65,536 env steps), so 60M env steps
  # give RARL 916 iterations; PPO gets 1,832, whose first 916 are exactly a 30M-step PPO run because
  # the schedules are constant.
  total_timesteps: 60_000_000
  snapshot_every: 10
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
