"""Exceptions for bad user input; the CLI prints them as one line, without a traceback."""

__all__ = ["InputError", "ConfigError", "TableError"]


class InputError(ValueError):
    """Bad input from the user (a file, a parameter, an array); the message names it."""


class ConfigError(InputError):
    """A configuration (optics, recipe) with an unknown key or an impossible value."""


class TableError(InputError):
    """A PSF table file that is missing, corrupted, of another format, or mismatched."""
