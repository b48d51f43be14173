"""Run folders: every file in one belongs to one run.

A run writes into a new folder (``runs/<command>-<time>``, or ``--out DIR``).
Creating it writes the folder's marker first, ``.delta-hil-run`` (which
command made it, when, and which version). An ``--out`` that already holds
anything is refused with one line; with ``--overwrite`` a run folder (it holds
the marker, and nothing but regular files: a run writes no folders and no
links) is emptied first, anything else is still refused, so ``--overwrite``
never deletes a project that happens to hold a ``config.toml`` or a
``report.json``, and a run cut short before its report can still be
overwritten. The folder is checked before anything runs and created only
once the configuration, the run options and the bus have been validated, so
a refused run leaves nothing behind.
"""
from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

from delta_hil import __version__
from delta_hil.errors import DeltaHilError, InputError, install_hint
from delta_hil.system.files import write_atomic

from .signals import signals_held

__all__ = ["RunFolderError", "WriteError", "RunFolder", "MARKER", "LOG_SUFFIXES", "check_log_name", "write_atomic", "BYTES_PER_SIM_S",
           "BUS_PROCESS_LOG", "RUN_FILES_LIKE_LOGS"]

#: what a run folder takes per simulated second, measured on the 15 s experiment with its figures:
#: ``sim`` 0.4 MB (telemetry.csv), ``run`` 1.0 MB (telemetry.csv, both nodes' row files, the bus log; the
#: emulated bus's timeline too); :meth:`RunFolder.check_space` asks for twice that and 20 MB more
BYTES_PER_SIM_S = {"sim": 0.4e6, "run": 1.0e6}

#: bus log formats python-can writes, by file extension
LOG_SUFFIXES = (".blf", ".asc", ".log", ".csv", ".trc", ".mf4")
#: the file that makes a folder a run folder, written when the folder is created
MARKER = ".delta-hil-run"
#: the emulated bus process's own output in a run folder (a name no bus log format uses)
BUS_PROCESS_LOG = "bus_process.txt"
#: the files a run writes itself whose names a bus log could take (a log format's extension): never ``--log``
RUN_FILES_LIKE_LOGS = ("plant.log", "controller.log", "telemetry.csv", "bus_timeline.csv")


class RunFolderError(InputError):
    """A bad ``--out`` or ``--log``: one line, exit status 2."""


class WriteError(DeltaHilError, RuntimeError):
    """A run's results could not be written (a full disk): one line, exit status 1."""


def check_log_name(name: str | None) -> str:
    """The bus log's file name inside the run folder (default ``bus.blf``)."""
    if name is None:
        return "bus.blf"
    p = Path(name)
    if p.name != name or name in ("", ".", ".."):
        raise RunFolderError(f"--log must be a file name inside the run folder (e.g. bus.asc), got {name!r}")
    if p.suffix.lower() not in LOG_SUFFIXES:
        raise RunFolderError(f"--log must end in .blf, .asc, .log (candump), .csv, .trc or .mf4, got {name!r}")
    if name.lower() in RUN_FILES_LIKE_LOGS:
        raise RunFolderError(f"--log {name}: the run writes a file of that name itself ({', '.join(RUN_FILES_LIKE_LOGS)} "
                             "are taken); name the bus log otherwise, e.g. bus.blf, bus.asc or bus.log")
    if p.suffix.lower() == ".mf4":
        try:
            import asammdf  # noqa: F401  (python-can's MF4 writer needs it)
        except ImportError:
            raise RunFolderError(f"--log {name}: an MF4 log needs asammdf: {install_hint('mf4')}") from None
    return name


class RunFolder:
    """A run folder, checked now and created by :meth:`create`."""

    def __init__(self, out: str | None, command: str, overwrite: bool = False) -> None:
        if out:
            self.path = Path(out)
        else:
            base = Path("runs") / f"{command}-{time.strftime('%Y%m%d-%H%M%S')}"
            self.path, n = base, 1
            while self.path.exists():
                n += 1
                self.path = base.with_name(f"{base.name}-{n}")
        self.overwrite, self.command = overwrite, command
        self.made = False  # create() made (or emptied) it: this command's to remove when nothing ran
        self._check()

    def _check(self) -> None:
        p = self.path
        if p.exists() and not p.is_dir():
            raise RunFolderError(f"--out {p} exists and is not a folder")
        if p.is_dir() and any(p.iterdir()):
            if not self.overwrite:
                raise RunFolderError(f"--out {p} is not empty: give a new folder, or --overwrite to empty a run folder")
            marker = p / MARKER
            if marker.is_symlink() or not marker.is_file():
                raise RunFolderError(f"--out {p} holds files but no run (no {MARKER}, which delta-hil writes into every "
                                     "run folder it makes): --overwrite empties only run folders")
            foreign = sorted(c.name + "/" if c.is_dir() else c.name for c in p.iterdir() if c.is_symlink() or not c.is_file())
            if foreign:
                raise RunFolderError(f"--out {p} holds what no run writes ({', '.join(foreign[:3])}"
                                     f"{', ...' if len(foreign) > 3 else ''}): --overwrite empties only run folders, "
                                     "which hold regular files alone")
        existing = p
        while not existing.exists():
            existing = existing.parent
        if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
            raise RunFolderError(f"--out {p}: cannot create it, {existing} is not a writable folder")

    def check_space(self, command: str, duration_s: float) -> None:
        """Refuse a run whose folder would not fit on its disk (twice the measured size per simulated second, and
        20 MB for the figures), with the figures: a full disk mid-run loses the end of the run."""
        need = 2 * BYTES_PER_SIM_S[command] * duration_s + 20e6
        existing = self.path
        while not existing.exists():
            existing = existing.parent
        free = shutil.disk_usage(existing).free
        if free < need:
            raise RunFolderError(f"--out {self.path}: a {duration_s:g} s {command} needs about {need / 1e6:.0f} MB "
                                 f"({BYTES_PER_SIM_S[command] / 1e6:g} MB per simulated second, twice over, and 20 MB "
                                 f"for the figures) and {free / 1e6:.0f} MB are free there")

    def create(self) -> Path:
        """Make the folder (emptied with ``--overwrite``); returns its path."""
        p = self.path
        if p.is_dir() and self.overwrite:
            self._check()  # again, at the moment of deleting: the folder may have changed since the command started
            for child in p.iterdir():
                child.unlink()
        try:
            with signals_held():  # the folder and the word that it is this command's, together
                p.mkdir(parents=True, exist_ok=True)
                self.made = True
            (p / MARKER).write_text(json.dumps({"command": self.command, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                                                "delta_hil": __version__}) + "\n")
        except OSError as exc:
            raise RunFolderError(f"--out {p}: cannot create it: {exc.strerror}") from None
        return p



def parquet_beside(csv_path: Path, numbers: bool = False) -> Path | None:
    """The CSV's table as Parquet beside it (``.parquet``), whole or not at all, when pyarrow is installed (the CSV
    stays the record); None without pyarrow. ``numbers``: every column is float64, read and written batch by batch
    (a long run's telemetry never in memory at once); else the types are inferred from the whole file."""
    try:
        import pyarrow as pa
        import pyarrow.csv as pacsv
        import pyarrow.parquet as pq
    except ImportError:
        return None
    out, tmp = csv_path.with_suffix(".parquet"), csv_path.with_name(f".{csv_path.stem}.parquet.tmp")
    try:
        if numbers:
            names = csv_path.open().readline().strip().split(",")
            reader = pacsv.open_csv(csv_path, convert_options=pacsv.ConvertOptions(column_types={n: pa.float64() for n in names}))
            with pq.ParquetWriter(tmp, reader.schema) as writer:
                for batch in reader:
                    writer.write_batch(batch)
        else:
            pq.write_table(pacsv.read_csv(csv_path), tmp)
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
        pa.default_memory_pool().release_unused()  # its allocator keeps what it freed (25 MB of a 15 s run's): back now
    return out
