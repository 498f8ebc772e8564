# A tiny study that runs end to end in a few minutes on two cores (7 min measured on a machine shared
# with seven other jobs, 2026-12-15):
#   orch tune configs/tune-quickstart.yaml --wait
# Four trials of PPO on Hopper, two at once, over the clip (strict to usual) and the learning rate.
# Every snapshot is scored on a heavier torso (the surrogate validation task) with two episodes;
# only the chosen snapshots are evaluated on the held-out, heavier torsos at the end.
name: tune-quickstart
description: PPO clip and lr chosen on torso mass 5, held out on torso masses 6 and 7.
source: hopper
train:
  algorithm: ppo
  seed: 0
  num_envs: 4
  horizon: 512
  batch_size: 64
  epochs: 10
  total_timesteps: 10240     # 5 iterations of 4 x 512 steps
  snapshot_every: 1
search:
  clip: {type: float, low: 0.01, high: 0.3, log: true}
  lr: {type: float, low: 1.0e-4, high: 1.0e-3, log: true}
validation:
  - {env: hopper, torso_mass: 5}
targets:
  - {env: hopper, torso_mass: [6, 7]}
objective:
  metric: best_snapshot      # the trial's best snapshot on validation (its iteration is chosen too)
  episodes: 2                # the validation budget per snapshot
  steps_per_seed: 1000
evaluate:                    # the full protocol on the held-out targets
  episodes: 4
  steps_per_seed: 1000
n_trials: 4
parallel: 2
sampler: {type: tpe, seed: 0}
pruner: {type: median, n_startup_trials: 2}
