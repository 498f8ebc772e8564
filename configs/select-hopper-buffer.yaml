# A real snapshot buffer for `orch select` (docs/tuning.md, "Measured"): Hopper PPO with the OpenAI
# Baselines ppo1 defaults (BENCHMARKS.md "Learning": hops at ~3,000+ by ~500k steps), two seeds of
# 614,400 env steps (300 iterations of 2048), a snapshot every 10 iterations (30 per run), and every
# snapshot evaluated on the source and on torso masses 1..8 with 4 episodes of 1000 steps.
# `python bench/select_regret.py select-hopper-buffer` then runs the selects on it.
# Measured 2026-12-23: 16.5 minutes wall (991 s) at nice 19 on the 2-core box loaded by other work
# (load average 2-18); source return of the last snapshots 2,062 and 3,237 (docs/tuning.md "Measured").
#   orch submit configs/select-hopper-buffer.yaml --wait
name: select-hopper-buffer
description: >-
  Hopper PPO (ppo1 defaults), 2 seeds x 614k env steps, 30 snapshots each, all on torso mass 1..8:
  the buffer that orch select's regrets are measured on.
source: hopper
train:
  algorithm: ppo
  seed: [0, 1]
  num_envs: 1
  horizon: 2048
  batch_size: 64
  epochs: 10
  clip: 0.2
  lr: 3.0e-4
  lr_schedule: linear
  clip_schedule: linear
  gamma: 0.99
  lam: 0.95
  total_timesteps: 614_400
  snapshot_every: 10
evaluate:
  episodes: 4
  steps_per_seed: 1000
  deterministic: true
  targets:
    - hopper
    - {set: hopper-torso-mass}
  threshold: 1000
