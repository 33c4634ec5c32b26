"""Errors raised for bad input, so callers can tell them from bugs."""


class GomGraphError(Exception):
    """Base class of the errors gom-graph raises on purpose."""


class InputError(GomGraphError, ValueError):
    """Input data (files, arrays, prompts, configs) is missing, malformed or inconsistent."""


class PriorUnavailableError(GomGraphError, RuntimeError):
    """A shape prior's weights cannot be found or loaded."""
