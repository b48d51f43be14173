"""The ``delta-hil`` command's first step: Ctrl-C while the application is still being imported (about 0.7 s)
exits 130 with one line, as it does once the command runs, not with a traceback."""
from __future__ import annotations

import sys
from collections.abc import Sequence

__all__ = ["main"]


def main(argv: Sequence[str] | None = None) -> int:
    """Import the command line and run it (see :func:`delta_hil.app.cli.main`)."""
    try:
        from .cli import main as run
    except KeyboardInterrupt:
        print("delta-hil: interrupted", file=sys.stderr)
        return 130
    return run(list(argv) if argv is not None else None)
