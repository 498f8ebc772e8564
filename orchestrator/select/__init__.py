"""Choosing snapshots on a surrogate validation task: the rules, pure functions over returns
(`rules`); `orch select`'s numbers from a buffer (`numbers`); the evaluations it needs and the scheduler
that does them (`jobs`); the report's selection section (`section`)."""
