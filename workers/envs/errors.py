"""The one error type of the env suite."""


class EnvParamError(ValueError):
    """A target env name or parameter is invalid; the message names the env and the parameter."""


def shown(value: object, limit: int = 60) -> str:
    """repr() of a user's value, cut to `limit` characters: error messages stay one short line."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[: limit - 5]}...{text[-2:]}"
