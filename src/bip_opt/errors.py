"""Exceptions of bip_opt.

Exceptions are for misuse (bad input, a model that lacks what is needed) and for
numerical failures that a caller cannot recover from silently.  A solver that
merely does not converge reports it in its result object instead.
"""

from __future__ import annotations

from typing import Iterable


class BipOptError(Exception):
    """Base class of every error raised by bip_opt."""


class ModelError(BipOptError):
    """The robot description lacks something the package needs."""


class FrameNotFound(ModelError):
    """A named frame, link or joint is missing from the robot description.

    Parameters
    ----------
    name : str
        The name that was looked for.
    available : iterable of str
        The names that do exist, listed in the message.
    kind : str
        What was looked for ("frame", "link", "joint").
    """

    def __init__(self, name: str, available: Iterable[str], kind: str = "frame", hint: str = ""):
        self.name = name
        self.kind = kind
        self.available = sorted(set(available))
        super().__init__(
            f"{kind} {name!r} not found in the robot description; "
            f"available {kind}s: {', '.join(self.available)}" + (f" ({hint})" if hint else "")
        )


class DimensionError(BipOptError, ValueError):
    """An array has the wrong shape.

    Parameters
    ----------
    what : str
        Name of the argument.
    expected : tuple of int
        Expected shape.
    actual : tuple of int
        Shape received.
    """

    def __init__(self, what: str, expected, actual):
        self.what = what
        self.expected = tuple(expected)
        self.actual = tuple(actual)
        super().__init__(f"{what}: expected shape {self.expected}, got {self.actual}")


class ArgumentError(BipOptError, ValueError):
    """A function was given an argument it cannot take: a phase kind or a closure size that
    does not exist, a guess from another kind of phase, arrays missing from a phase file.
    The message names the argument and what it must be.  (A ValueError too, for callers
    that catch one.)"""


class ParameterError(BipOptError, ValueError):
    """A parameter of a library call has a value it cannot take: the message names the
    parameter, the value and the limit.

    The command line names its own flag instead (:meth:`named`): the library does not know
    which flag, if any, a value came from.

    Parameters
    ----------
    param : str
        The parameter's name (``workers``, ``scheduler``, ``rate_hz``...).
    value : object
    limit : str
        What the value must be, or why it cannot be used.  With ``refs``, a template in
        which ``{name}`` stands for each other parameter it names.
    refs : tuple of str
        The other parameters ``limit`` names.
    """

    def __init__(self, param: str, value, limit: str, refs: tuple = ()):
        self.param = param
        self.value = value
        self.limit = limit
        self.refs = tuple(refs)
        super().__init__(self.named({}))

    def named(self, names: dict) -> str:
        """The message with each parameter called by its name in ``names`` (parameter ->
        command-line flag), or by its own where ``names`` has none."""
        limit = self.limit.format(**{r: names.get(r, r) for r in self.refs}) if self.refs else self.limit
        return f"{names.get(self.param, self.param)} = {self.value!r}: {limit}"


class ConfigError(BipOptError, ValueError):
    """A configuration value is out of its admissible range or unknown.

    The message names the key, the value and the limit.
    """

    def __init__(self, key: str, value, limit: str):
        self.key = key
        self.value = value
        self.limit = limit
        super().__init__(f"config key {key!r} = {value!r}: {limit}")


def check_shape(what: str, array, expected) -> None:
    """Raise :class:`DimensionError` unless ``array.shape == expected``."""
    shape = getattr(array, "shape", None)
    if shape is None or tuple(shape) != tuple(expected):
        raise DimensionError(what, expected, () if shape is None else shape)
