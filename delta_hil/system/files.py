"""Files that are there whole or not at all, and JSON with finite numbers only."""
from __future__ import annotations

import math
import os
import stat
from pathlib import Path
from typing import Any

__all__ = ["write_atomic", "finite_json"]


def finite_json(x: Any) -> Any:
    """``x`` with every NaN or infinite float as None (JSON has neither), through dicts, lists and tuples."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: finite_json(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [finite_json(v) for v in x]
    return x


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` so that a regular file is there whole or not at all: a temporary file beside it,
    flushed to the disk, then renamed over it (a full disk leaves the old file, or none, never a torn one).

    What is not a regular file is never replaced: a symbolic link is followed and its target written that way (the
    link stays), a FIFO or a device (``/dev/stdout``) is opened and written as it is, a folder is an error. OSError
    as the system gave it."""
    try:
        mode = os.stat(path).st_mode  # through links
    except FileNotFoundError:
        mode = None
    if mode is not None and stat.S_ISDIR(mode):
        raise IsADirectoryError(21, "Is a directory", str(path))
    if mode is not None and not stat.S_ISREG(mode):
        with open(path, "w") as fh:
            fh.write(text)
        return
    target = Path(os.path.realpath(path))  # a link's target (also a dangling link's), or the path itself
    tmp = target.with_name(f".{target.name}.tmp")
    try:
        with open(tmp, "w") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
