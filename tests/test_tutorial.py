"""docs/tutorial.md, followed as a newcomer would: every ``$`` command of its ``console`` blocks runs, in order, in a
folder of its own with the repository's examples, and prints what the page says it prints.

What the page shows of an output is matched line by line: a line of ``...`` stands for any lines, ``...`` inside a
line for any words, and every number for any number (the figures differ in their last digits from machine to
machine); runs of spaces are one. Lines before the first ``...`` start the output and lines after the last end it.
``delta-hil run`` without ``--mode`` runs in lockstep here: whether a loaded test host keeps real time is not what the
page shows (the summary's lines are the same in both modes).
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TUTORIAL = ROOT / "docs" / "tutorial.md"
NUMBER = r"[-+]?\d+(?:\.\d+)?"


def steps(text: str) -> list[tuple[str, list[str]]]:
    """The page's commands, each with the lines it shows of the command's output."""
    found: list[tuple[str, list[str]]] = []
    for block in re.findall(r"^```console\n(.*?)^```", text, re.S | re.M):
        for line in block.splitlines():
            if line.startswith("$ "):
                found.append((line[2:], []))
            elif found:
                found[-1][1].append(line)
    return found


def _pattern(shown: str) -> re.Pattern[str]:
    parts = []
    for token in re.split(r"(\.\.\.|" + NUMBER + r"|\s+)", shown.strip()):
        if token == "...":
            parts.append(".*?")
        elif re.fullmatch(NUMBER, token or "x"):
            parts.append(NUMBER)
        elif token and token.isspace():
            parts.append(r"\s+")
        elif token:
            parts.append(re.escape(token))
    return re.compile("".join(parts))


def matches(shown: list[str], printed: list[str]) -> str:
    """'' when ``printed`` is what ``shown`` says; else the first shown line not found where it should be."""
    segments: list[list[str]] = [[]]
    for line in shown:
        if line.strip() == "...":
            segments.append([])
        else:
            segments[-1].append(line)
    anchored_start, anchored_end = bool(segments[0]), bool(segments[-1])
    at = 0
    for n, segment in enumerate(segments):
        if not segment:
            continue
        patterns = [_pattern(line) for line in segment]
        last = len(printed) - len(segment)
        starts = [at] if n == 0 and anchored_start else range(at, last + 1)
        for start in starts:
            if all(p.fullmatch(printed[start + i].strip()) for i, p in enumerate(patterns)):
                at = start + len(segment)
                break
        else:
            return segment[0]
    if anchored_end and at != len(printed):
        return f"(the output goes on after {segments[-1][-1]!r})"
    return ""


def test_the_matching_reads_the_page_as_it_says():
    printed = ["status  completed", "controller  gpi-smith", "Cartesian RMS 1.996 mm (max 3.533)", "written runs/x/"]
    assert matches(["status completed", "...", "Cartesian RMS 2.1 mm (max 9)", "..."], printed) == ""
    assert matches(["...", "Cartesian RMS ... mm (max ...)", "written runs/x/"], printed) == ""
    assert matches(["controller gpi-smith", "..."], printed) == "controller gpi-smith"  # not where the output starts
    assert matches(["...", "Cartesian RMS 1 mm"], printed)  # a word that is not there
    assert matches(["status completed"], printed)  # the output goes on
    assert steps("```console\n$ a b\nout\n...\n$ c\n```\n```sh\n$ not run\n```\n") == [("a b", ["out", "..."]), ("c", [])]


@pytest.mark.hil
@pytest.mark.slow
def test_every_command_of_the_tutorial_prints_what_the_page_says(tmp_path):
    pytest.importorskip("starlette")  # the live page's step
    shutil.copytree(ROOT / "examples", tmp_path / "examples")
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}
    env.pop("PYTHONPATH", None)
    commands = steps(TUTORIAL.read_text())
    assert len(commands) >= 10
    for command, shown in commands:
        if command.startswith("delta-hil run") and "--mode" not in command:
            command += " --mode lockstep"
        done = subprocess.run(["bash", "-c", command], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600,
                              stdin=subprocess.DEVNULL)
        assert done.returncode == 0, f"$ {command}\n{done.stdout}\n{done.stderr}"
        printed = [line.rstrip() for line in done.stdout.splitlines()]
        missing = matches(shown, printed)
        assert not missing, f"$ {command}\nthe page shows {missing!r}; it printed:\n" + "\n".join(printed)
