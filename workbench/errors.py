"""Error types of the workbench.

Every user-facing validation failure raises :class:`ConfigError`, a ``ValueError`` whose
message is one line that names the offending field and the allowed values.  The CLI turns it
into that line on stderr and exit code 2, without a traceback.  A message of the documented
form ``must be one of a, b, c; got 'x'`` gets the closest allowed name appended
(``(did you mean 'a'?)``), so every name check has a did-you-mean wherever it is raised; so
does an unknown key, ``unknown key; allowed keys: a, b, c`` (the key is the field's last part).
"""

from __future__ import annotations

import difflib
import re

#: The documented shape of a bad-name message, ``must be one of a, b, c; got 'x'``: any error of
#: that shape gets the closest allowed name appended, whichever module raised it.
_CHOICE = re.compile(r"must be one of (?P<allowed>[^;]+); got (?P<q>['\"])(?P<value>[^'\"]{1,200})(?P=q)$")
#: An unknown configuration key, ``unknown key; allowed keys: a, b, c``: the key is the last
#: part of the field's dotted name.
_UNKNOWN_KEY = re.compile(r"^unknown key; allowed keys: (?P<allowed>.+)$")


def _hint(field: str, message: str) -> str:
    if "did you mean" in message:
        return ""
    m = _CHOICE.search(message)
    value = m.group("value") if m else None
    if m is None:
        m = _UNKNOWN_KEY.search(message)
        if m is None:
            return ""
        value = field.rsplit(".", 1)[-1]
    allowed = [a.strip() for a in m.group("allowed").split(",")]
    close = difflib.get_close_matches(value, allowed, n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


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
        message = str(message) + _hint(str(field), str(message))
        self.field = field
        self.reason = message
        super().__init__(f"{field}: {message}")


class ConfigTypeError(ConfigError, TypeError):
    """A configuration value has the wrong type (also a ``TypeError``)."""
