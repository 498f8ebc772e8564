"""What a failed job's error tells the event loop: the line it shows, and whether a retry can help."""

from __future__ import annotations


def one_line_error(exc: BaseException) -> str:
    """The last line of an error (Ray wraps the worker's traceback above it)."""
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text.splitlines()[-1] if text else ''}"


def is_non_finite(exc: BaseException) -> bool:
    """Training diverged (NaN or inf); Ray's error for it is also an instance of the job's error type.
    A retry from the same snapshot diverges again."""
    from workers.errors import NonFiniteError

    return isinstance(exc, NonFiniteError) or isinstance(getattr(exc, "cause", None), NonFiniteError)
