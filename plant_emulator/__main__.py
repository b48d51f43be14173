"""``python -m plant_emulator``: the virtual rig as a CAN node."""
import sys

from .node import main

sys.exit(main())
