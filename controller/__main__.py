"""``python -m controller``: the controller as a CAN node."""
import sys

from delta_hil.core.startup import skip_mf4

skip_mf4()  # a node never reads or writes an MF4 log: python-can need not import asammdf for it

from .node import main  # noqa: E402

sys.exit(main())
