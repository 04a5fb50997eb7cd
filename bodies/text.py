"""Text for users: values shown in error messages with bounds, strings from files escaped.

An error line quotes what it refuses, and what it refuses may be huge (a YAML alias bomb expands to
gigabytes) or hostile (an entry name with terminal control characters forges output lines). `shown(v)` is
`repr(v)` built by `reprlib` (a few items per container, a few levels deep, so it costs the same for any
size of value) and cut to `limit` characters; `clean(s)` escapes a string to print as it is, unquoted.
"""

from __future__ import annotations

import reprlib

_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxlist, _REPR.maxtuple, _REPR.maxdict, _REPR.maxset = 3, 8, 8, 6, 6
_REPR.maxstring, _REPR.maxother, _REPR.maxlong = 80, 80, 40


def shown(value: object, limit: int = 100) -> str:
    """repr(value) in at most about `limit` characters (escaped: a str's repr has no control characters)."""
    text = _REPR.repr(value)
    return text if len(text) <= limit else f"{text[:limit]}..."


def clean(text: str, limit: int = 200) -> str:
    """`text` for a terminal: printable characters as they are, every other one escaped (\\x1b, \\n), cut."""
    out = text if text.isprintable() else "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)
    return out if len(out) <= limit else f"{out[:limit]}..."
