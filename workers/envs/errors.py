"""The one error type of the env suite."""


class EnvParamError(ValueError):
    """A target env name or parameter is invalid; the message names the env and the parameter."""


class ModelError(ValueError):
    """MuJoCo refused a model; the message is MuJoCo's whole reason on one line."""


def mujoco_reason(exc: BaseException) -> str:
    """MuJoCo's error text on one line: its lines ("Error: repeated name 'torso' in body", "Element
    'body', line 26") joined with "; " so that whoever keeps only the last line keeps the reason."""
    return "; ".join(line.strip() for line in str(exc).splitlines() if line.strip())


def shown(value: object, limit: int = 60) -> str:
    """repr() of a user's value, cut to `limit` characters: error messages stay one short line."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[: limit - 5]}...{text[-2:]}"
