"""``python -m controller`` and the ``delta-hil-controller`` command: the controller as a CAN node."""
from __future__ import annotations

import sys
from collections.abc import Sequence

from delta_hil.system.startup import run_without_mf4

__all__ = ["main"]


def main(argv: Sequence[str] | None = None) -> int:
    """Run the node (:func:`controller.node.main`, the same exit codes) without python-can's MF4 libraries: a node never
    reads or writes an MF4 log."""
    return run_without_mf4("controller.node", argv)


if __name__ == "__main__":
    sys.exit(main())
