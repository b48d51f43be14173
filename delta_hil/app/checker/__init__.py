"""Protocol conformance checker (``delta-hil check``): does a node speak ``dbc/delta_hil.dbc`` correctly?

Passive: every frame seen (live on a bus, or from a log file) is checked against
the DBC. Active: the checker plays the counterpart of the node under test.
Each check ends as pass, fail or skip with its figures; :func:`Report.as_dict`
is the JSON file.

Stricter than the nodes' receivers on purpose: any gap in an alive counter is a
finding here (a receiver bridges up to two lost frames).

The parts: :mod:`.report` (options, checks, the report), :mod:`.passive` (frames against the rules) and
:mod:`.active` (the checker as the counterpart of the node under test).
"""
from .active import check_controller, check_plant
from .passive import PassiveChecker, explain_timing, listen
from .report import Check, CheckOptions, Report

__all__ = ["CheckOptions", "Check", "PassiveChecker", "Report", "listen", "check_plant", "check_controller",
           "explain_timing"]
