"""The tick protocol's two pure pieces: pairing a tick's feedback frames, and gating a command to its tick.

Both take decoded frames (name, physical values, the E2E alive counter) and
keep no bus or clock, so the nodes, the checker's active modes and the fuzz
tests use the same code.
"""
from __future__ import annotations

from collections.abc import Mapping
from typing import Any

__all__ = ["FeedbackAssembler", "CommandGate", "unwrap_tick"]

Counts = tuple[int, int, int]


def unwrap_tick(low_bits: int, expected: int, bits: int) -> int:
    """The full tick number nearest to ``expected`` whose low ``bits`` bits are ``low_bits``."""
    span = 1 << bits
    half = span >> 1
    return expected + ((low_bits - expected + half) % span - half)


class FeedbackAssembler:
    """Feedback1 (tick, count 1) and Feedback2 (counts 2 and 3) of one tick share their E2E alive counter.

    :meth:`feed` returns (full tick number, the three raw counters) when a pair is
    complete; a partner that never comes is dropped when the next pair completes.
    """

    def __init__(self) -> None:
        self._fb1: dict[int, tuple[int, int]] = {}  # alive counter -> (tick mod 65536, count1)
        self._fb2: dict[int, tuple[int, int]] = {}  # alive counter -> (count2, count3)

    def feed(self, name: str, values: Mapping[str, Any], counter: int, expected_tick: int) -> tuple[int, Counts] | None:
        """One decoded Feedback1/Feedback2 frame; ``expected_tick`` resolves the 16-bit tick number."""
        if name == "Feedback1":
            self._fb1[counter] = (int(values["Tick"]), int(values["Count1"]))
        elif name == "Feedback2":
            self._fb2[counter] = (int(values["Count2"]), int(values["Count3"]))
        else:
            return None
        if counter not in self._fb1 or counter not in self._fb2:
            return None
        (tick16, c1), (c2, c3) = self._fb1.pop(counter), self._fb2.pop(counter)
        self._fb1.clear()
        self._fb2.clear()
        return unwrap_tick(tick16, expected_tick, 16), (c1, c2, c3)

    @property
    def pending(self) -> int:
        """Frames waiting for their partner."""
        return len(self._fb1) + len(self._fb2)


class CommandGate:
    """Command k carries the low 10 bits of the feedback tick it answers; only the answer to tick k is applied.

    :meth:`accept` gives the DAC codes of a Command for tick k, or None for an
    answer to another tick (late, or a burst of stale frames), which it counts.
    """

    def __init__(self, lsb_v: float, wrap: int) -> None:
        self.lsb = lsb_v
        self.wrap = wrap  # the Command tick's modulus (Codec.wrap("Command", "Tick"))
        self.mask = wrap - 1
        self.late = 0

    def accept(self, values: Mapping[str, Any], k: int) -> Counts | None:
        if int(values["Tick"]) != k & self.mask:
            self.late += 1
            return None
        lsb = self.lsb
        return (round(values["V1"] / lsb), round(values["V2"] / lsb), round(values["V3"] / lsb))
