"""Errors a job raises for results that must not be retried."""

from __future__ import annotations


class NonFiniteError(RuntimeError):
    """Training produced a NaN or infinite loss or parameter: the run is failed, not retried (a retry
    from the same snapshot and config diverges again)."""
