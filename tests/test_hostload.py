"""The suite's own plugin (tests/hostload.py): a failing test reports how busy the host was while it ran."""
import os
import time

import pytest

from delta_hil.system.hostload import HostCounters, describe, host_load
from hostload import SECTION

pytest_plugins = ("pytester",)


def test_the_counters_read_the_kernels_files_as_they_are_laid_out(tmp_path):
    pressure, stat = tmp_path / "cpu", tmp_path / "stat"
    pressure.write_text("some avg10=1.00 avg60=0.50 avg300=0.10 total=2500000\nfull avg10=0.00 avg60=0.00 avg300=0.00 total=0\n")
    hz = os.sysconf("SC_CLK_TCK")
    stat.write_text(f"cpu  100 0 50 900 3 0 2 {3 * hz} 0 0\ncpu0 50 0 25 450 1 0 1 {hz} 0 0\n")
    got = HostCounters.now(pressure, stat)
    assert got.cpu_wait_s == 2.5
    assert got.steal_s == 3.0
    missing = HostCounters.now(tmp_path / "none", tmp_path / "none")
    assert missing.cpu_wait_s is None and missing.steal_s is None


def test_the_line_is_the_share_of_the_wall_time_and_the_stolen_time():
    line = describe(host_load(HostCounters(10.0, 1.0, 100.0), HostCounters(13.0, 1.25, 104.0)))
    assert "over 4.0 s" in line
    assert "waited for a CPU 75 % of the time" in line
    assert "stole 0.25 s" in line
    assert "not available" in describe(host_load(HostCounters(None, None, 0.0), HostCounters(None, None, 1.0)))


@pytest.mark.skipif(not os.path.exists("/proc/pressure/cpu"), reason="no pressure-stall figures in this kernel")
def test_two_processes_busy_on_one_cpu_show_as_waiting():
    """An independent load: two processes that spin for 0.5 s pinned to one CPU keep one of them runnable and
    waiting for it all of that time, so the figure is near 100 %; above 30 % leaves room for the scheduler's own
    ways (the fork, the pinning)."""
    before = HostCounters.now()
    stop = time.monotonic() + 0.5
    pid = os.fork()
    if pid == 0:  # a second process, pinned with this one: one of the two always waits
        try:
            os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
            while time.monotonic() < stop:
                pass
        finally:
            os._exit(0)
    mask = os.sched_getaffinity(0)
    try:
        os.sched_setaffinity(0, {min(mask)})
        while time.monotonic() < stop:
            pass
    finally:
        os.sched_setaffinity(0, mask)
        os.waitpid(pid, 0)
    after = HostCounters.now()
    share = (after.cpu_wait_s - before.cpu_wait_s) / (after.wall_s - before.wall_s)
    assert share > 0.3, describe(host_load(before, after))


def test_a_failing_test_carries_the_section_and_a_passing_one_does_not(pytester):
    pytester.makepyfile("def test_fails():\n    assert 1 == 2\n\ndef test_passes():\n    pass\n")
    result = pytester.runpytest_inprocess("-p", "hostload", "-p", "no:xdist", "-p", "no:cacheprovider")
    result.assert_outcomes(failed=1, passed=1)
    result.stdout.fnmatch_lines([f"*{SECTION}*", "over * s, *"])
    assert result.stdout.str().count(SECTION) == 1
