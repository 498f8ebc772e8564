"""The one error type of the env suite."""


class EnvParamError(ValueError):
    """A target env name or parameter is invalid; the message names the env and the parameter."""
