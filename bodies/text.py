"""Text from users and for them: files read with bounds, values shown in error messages with bounds.

`read_regular_file(path, cap)` reads a user's file only if it is a regular file of at most `cap` bytes: a FIFO
or a device (`/dev/zero`, a named pipe nobody writes) would block or read until memory runs out. It opens
with O_NONBLOCK (opening a FIFO does not wait for a writer) and checks what it opened, not the name.

An error line quotes what it refuses, and what it refuses may be huge (a YAML alias bomb expands to
gigabytes) or hostile (an entry name with terminal control characters forges output lines). `shown(v)` is
`repr(v)` built by `reprlib` (a few items per container, a few levels deep, so it costs the same for any
size of value) and cut to `limit` characters; `clean(s)` escapes a string to print as it is, unquoted.
"""

from __future__ import annotations

import os
import reprlib
import stat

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


class FileReadError(OSError):
    """A file that is not there, not a regular file, too big or unreadable; str() is the reason, unprefixed."""


def read_regular_file(path: str | os.PathLike[str], cap: int, what: str = "file") -> bytes:
    """The bytes of a regular file of at most `cap` bytes; FileReadError saying why not (no file, a folder,
    a FIFO or device, too big, unreadable). Never blocks on a FIFO, never reads more than `cap` + 1 bytes."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise FileReadError("no such file") from None
    except IsADirectoryError:
        raise FileReadError(f"a folder, not a {what}") from None
    except OSError as exc:
        raise FileReadError(f"cannot read: {exc.strerror or exc}") from None
    try:
        info = os.fstat(fd)
        if stat.S_ISDIR(info.st_mode):
            raise FileReadError(f"a folder, not a {what}")
        if not stat.S_ISREG(info.st_mode):
            kind = ("a named pipe (FIFO)" if stat.S_ISFIFO(info.st_mode) else "a device" if stat.S_ISCHR(info.st_mode)
                    or stat.S_ISBLK(info.st_mode) else "a socket" if stat.S_ISSOCK(info.st_mode) else "not a file")
            raise FileReadError(f"{kind}, not a regular file: only regular files are read")
        if info.st_size > cap:
            raise FileReadError(f"{info.st_size:,} bytes; a {what} may have at most {cap:,}")
        chunks, total = [], 0
        while total <= cap:
            chunk = os.read(fd, min(1 << 20, cap + 1 - total))
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
        if total > cap:
            raise FileReadError(f"over {cap:,} bytes (it grew while read); a {what} may have at most {cap:,}")
        return b"".join(chunks)
    except FileReadError:
        raise
    except OSError as exc:
        raise FileReadError(f"cannot read: {exc.strerror or exc}") from None
    finally:
        os.close(fd)
