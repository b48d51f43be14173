"""``python -m plant_emulator`` and the ``delta-hil-plant`` command: the virtual rig as a CAN node."""
from __future__ import annotations

import sys
from collections.abc import Sequence

from delta_hil.core.startup import skip_mf4

__all__ = ["main"]


def main(argv: Sequence[str] | None = None) -> int:
    """Keep python-can's MF4 libraries out (a node never reads or writes an MF4 log), then run the node
    (:func:`plant_emulator.node.main`): the same exit codes."""
    skip_mf4()
    from .node import main as run

    return run(argv)


if __name__ == "__main__":
    sys.exit(main())
