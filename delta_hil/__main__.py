"""``python -m delta_hil``: the ``delta-hil`` command line."""
import sys

from delta_hil.app.cli import main

sys.exit(main())
