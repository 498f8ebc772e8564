"""Errors the database layer raises; callers never see SQLAlchemy's own."""


class DatabaseError(Exception):
    """The database could not do what was asked (unreachable, locked, schema mismatch)."""


class DatabaseUnavailable(DatabaseError):
    """The database server could not be reached or dropped the connection; trying again may work."""


class DuplicateError(DatabaseError):
    """A row that must be unique already exists (a snapshot or evaluation recorded twice)."""


class NotFoundError(DatabaseError):
    """A named experiment or row does not exist."""


class SchemaVersionError(DatabaseError):
    """The database's schema is at another revision than this orch's (`orch db upgrade` moves it on)."""

    def __init__(self, message: str, *, hint: str) -> None:
        super().__init__(message)
        self.hint = hint


class NewerSchemaError(SchemaVersionError):
    """The database's schema is at a revision this orch does not know: a newer orch's."""
