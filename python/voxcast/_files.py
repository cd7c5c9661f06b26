"""File-system helpers shared by the writers."""

from __future__ import annotations

import os


def _umask() -> int:
    """The process's umask, read without changing it where Linux's /proc tells it."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    old = os.umask(0o022)
    os.umask(old)
    return old


def new_file_mode() -> int:
    """The mode ``open()`` gives a new file: 0o666 less the umask (``tempfile.mkstemp`` gives
    0o600, which a file renamed into place must not keep)."""
    return 0o666 & ~_umask()
