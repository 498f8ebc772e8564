"""The project's exceptions, and how the CLI shows them: one line on stderr, a hint, an exit code."""

from __future__ import annotations

from dataclasses import dataclass

EXIT_BAD_INPUT = 2
EXIT_FAILURE = 1
MAX_MESSAGE = 400
"""characters of an error line: a message that echoes a user's value never runs longer"""


def one_line(text: str, limit: int = MAX_MESSAGE) -> str:
    """`text` with its line breaks folded, cut to `limit` characters."""
    text = " ".join(text.split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


class OrchError(Exception):
    """Base of errors shown to users as one line (plus an optional hint)."""

    exit_code = EXIT_FAILURE
    hint: str | None = None

    def __init__(self, message: str, *, hint: str | None = None) -> None:
        super().__init__(one_line(message))
        if hint is not None:
            self.hint = one_line(hint)


class SpecError(OrchError):
    """A grid or tune file is invalid. The message names the file and the key."""

    exit_code = EXIT_BAD_INPUT

    def __init__(self, path: str, key: str | None, message: str, *, hint: str | None = None) -> None:
        where = f"{path}: {key}: " if key else f"{path}: "
        super().__init__(where + message, hint=hint)
        self.path = path
        self.key = key


class BadInputError(OrchError):
    """Bad arguments on the command line (unknown experiment, forbidden SQL, ...)."""

    exit_code = EXIT_BAD_INPUT


@dataclass(frozen=True)
class ShownError:
    message: str
    hint: str | None
    exit_code: int


def describe_error(exc: BaseException) -> ShownError | None:
    """Map an exception to what the CLI prints; None for errors that are bugs (let them raise)."""
    from db.errors import DatabaseError, NewerSchemaError, NotFoundError, SchemaVersionError
    from db.lease import LeaseHeldError, LeaseLostError
    from db.readonly import QueryError, ReadOnlyViolation
    from db.store import CorruptObjectError, StoreError

    if isinstance(exc, OrchError):
        return ShownError(str(exc), exc.hint, exc.exit_code)
    if isinstance(exc, ReadOnlyViolation):  # its message says what is allowed
        return ShownError(str(exc), None, EXIT_BAD_INPUT)
    if isinstance(exc, QueryError):  # the user's query: its hint lists the tables and views
        return ShownError(str(exc), exc.hint, EXIT_BAD_INPUT)
    if isinstance(exc, NotFoundError):
        return ShownError(str(exc), "`orch status` lists experiments", EXIT_BAD_INPUT)
    if isinstance(exc, CorruptObjectError):
        return ShownError(
            str(exc),
            "the object store was modified; `orch resume EXPERIMENT --run RUN` trains the snapshot's "
            "run again from its last snapshot that verifies",
            1,
        )
    if isinstance(exc, StoreError):
        return ShownError(str(exc), "check ORCH_STORE_URL", 1)
    if isinstance(exc, LeaseHeldError):
        return ShownError(str(exc), f"`orch status {exc.experiment}` shows its progress", EXIT_BAD_INPUT)
    if isinstance(exc, LeaseLostError):
        return ShownError(
            str(exc), "another scheduler runs the experiment now; this one wrote nothing more", 1
        )
    if isinstance(exc, NewerSchemaError):  # the wrong orch for this database: nothing to retry
        return ShownError(str(exc), exc.hint, EXIT_BAD_INPUT)
    if isinstance(exc, SchemaVersionError):
        return ShownError(str(exc), exc.hint, 1)
    if isinstance(exc, DatabaseError):
        return ShownError(str(exc), "check ORCH_DB_URL", 1)
    return None
