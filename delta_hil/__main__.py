"""``python -m delta_hil``: the ``delta-hil`` command line."""
import sys

from delta_hil.app.entry import main

sys.exit(main())
