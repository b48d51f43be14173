"""A pytest plugin: a test that fails says how busy the host was while it ran, so a failure on a loaded machine can
be told from a defect in one reading: the kernel's CPU pressure and stolen time (:mod:`delta_hil.system.hostload`),
read when the test's call starts and ends. Where the kernel has neither, the section says so.
"""
from __future__ import annotations

import pytest

from delta_hil.system.hostload import HostCounters, describe, host_load

SECTION = "host during the test"


_BEFORE = pytest.StashKey[HostCounters]()


@pytest.hookimpl(wrapper=True)
def pytest_runtest_call(item: pytest.Item):
    item.stash[_BEFORE] = HostCounters.now()
    return (yield)


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo):
    report = yield
    before = item.stash.get(_BEFORE, None)
    if report.when == "call" and report.failed and before is not None:
        report.sections.append((SECTION, describe(host_load(before, HostCounters.now()))))
    return report

