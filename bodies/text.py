"""Text for users: strings from files escaped before they are printed.

`clean(s)` escapes a string (a file or entry name, say) to print as it is, unquoted: terminal control
characters in a name would otherwise forge output lines.
"""

from __future__ import annotations


def clean(text: str, limit: int = 200) -> str:
    """`text` for a terminal: printable characters as they are, every other one escaped (\\x1b, \\n), cut."""
    out = text if text.isprintable() else "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)
    return out if len(out) <= limit else f"{out[:limit]}..."
