"""Error types of the workbench.

Every user-facing validation failure raises :class:`ConfigError`, a ``ValueError`` whose
message is one line that names the offending field and the allowed values.  The CLI turns it
into that line on stderr and exit code 2, without a traceback.
"""

from __future__ import annotations


class ConfigError(ValueError):
    """A configuration value, file or command-line option is invalid.

    Parameters
    ----------
    field : str
        Dotted name of the offending field, for example ``"timing.step"``.
    message : str
        What is wrong and which values are allowed.
    """

    def __init__(self, field: str, message: str):
        self.field = field
        self.reason = message
        super().__init__(f"{field}: {message}")


class ConfigTypeError(ConfigError, TypeError):
    """A configuration value has the wrong type (also a ``TypeError``)."""
