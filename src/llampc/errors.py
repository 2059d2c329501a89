"""Exceptions of the package. ``LlampcInputError`` is bad user input: the CLI prints its message on
one line and exits with code 2 (no traceback)."""


class LlampcInputError(ValueError):
    """Bad input from a user: a file, a config key or value, a CLI option."""


class TrackError(LlampcInputError):
    """A track file or polyline that does not describe a usable closed track."""


class ConfigError(LlampcInputError):
    """A configuration key that does not exist or a value of the wrong type or range."""
