# Thesis §5.2, Fig. 5.3: learning curves of PPO and RARL / SC-RARL / ACC-RARL on the standard Hopper,
# each over 1.875M protagonist steps per env (916 iterations; the RARL family's adversary rollouts come
# on top), the §5.2 Hopper optimum (clip 0.3, lr 3e-4, a minibatch of 512 in all), 16 envs x 2048
# steps, rewards scaled by 0.1 for the critic: the readings that reproduce the thesis's source-task
# learning (docs/thesis.md). Evaluated on the source env only: the training curves and the
# source-return curve of every 10th snapshot.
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
  timesteps_counted: protagonist      # 30M protagonist steps: 916 iterations for every algorithm
  total_timesteps: 30_000_000
  snapshot_every: 10
evaluate:
  episodes: 32                        # seeds 0..31
  steps_per_seed: 2048
  deterministic: true
  targets: [hopper]
  threshold: 2500                     # "between 2000 and 2500" is satisfactory (§5.3.1)
