"""``python -m controller``: the controller as a CAN node."""
import sys

from .node import main

sys.exit(main())
