"""``python -m delta_hil.bus.emulated``: one emulated bus until SIGINT or SIGTERM (``delta-hil bus``)."""
import sys

from delta_hil.system.startup import skip_mf4

skip_mf4()  # the bus process never reads or writes an MF4 log: python-can need not import asammdf

from .client import main  # noqa: E402

sys.exit(main())
