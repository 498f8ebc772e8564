"""Tuning: a tune file (`spec`), the Optuna study driven from inside the scheduler (`tuner`), its
storage in the experiment database (`storage`), and what `orch status` and the report show of a study
(`status`, `report`)."""
