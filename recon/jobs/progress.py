"""Progress of a batch: a live display on a terminal, plain log lines otherwise.

:func:`make_progress` picks :class:`LiveProgress` when the stream is a terminal (a line per
running scan with its elapsed time, and an overall line with counts and ETA, redrawn twice a
second) and :class:`LogProgress` when it is not (one line per finished scan, with the ETA).
Both receive the events :func:`recon.jobs.batch.run_batch` sends: ``begin``, ``start``,
``finish``, ``end``.
"""

from __future__ import annotations

import sys
import threading
import time
from typing import Any, TextIO


def format_duration(seconds: float | None) -> str:
    if seconds is None:
        return "–"
    seconds = max(0.0, float(seconds))
    if seconds < 60:
        return f"{seconds:.0f} s" if seconds >= 10 else f"{seconds:.1f} s"
    m, s = divmod(int(round(seconds)), 60)
    if m < 60:
        return f"{m}m{s:02d}s"
    h, m = divmod(m, 60)
    return f"{h}h{m:02d}m"


class _Counts:
    """What both displays track: totals, finished scans, and the ETA from the finish rate."""

    def __init__(self) -> None:
        self.lock = threading.RLock()
        self.total = 0
        self.skipped = 0
        self.ok = 0
        self.failed = 0
        self.running: dict[str, tuple[int, float]] = {}  # name -> (attempt, start time)
        self.t0 = time.monotonic()

    def begin(self, names, skipped) -> None:
        with self.lock:
            self.total = len(names)
            self.skipped = len(skipped)
            self.t0 = time.monotonic()

    @property
    def finished(self) -> int:
        return self.ok + self.failed

    @property
    def to_run(self) -> int:
        return self.total - self.skipped

    def eta(self) -> float | None:
        if self.finished == 0:
            return None
        rate = self.finished / max(time.monotonic() - self.t0, 1e-9)
        return (self.to_run - self.finished) / rate

    def _record(self, name: str, row: dict[str, Any]) -> None:
        self.running.pop(name, None)
        if row["status"] == "ok":
            self.ok += 1
        elif row["status"] == "failed":
            self.failed += 1

    def overall(self) -> str:
        return (
            f"[{self.finished}/{self.to_run}] {self.ok} ok, {self.failed} failed"
            + (f", {self.skipped} unchanged" if self.skipped else "")
            + f" · elapsed {format_duration(time.monotonic() - self.t0)} · ETA {format_duration(self.eta())}"
        )


def _row_line(name: str, row: dict[str, Any]) -> str:
    if row["status"] == "ok":
        wt = row.get("watertight")
        shape = "watertight" if wt else ("open" if wt is not None else "topology not checked")
        tries = f", {row['attempts']} attempts" if (row.get("attempts") or 1) > 1 else ""
        return f"ok      {name}: {row.get('faces', 0):,} faces, {shape} ({format_duration(row.get('wall_seconds'))}{tries})"
    return f"FAILED  {name}: {row.get('error')}"


class LogProgress(_Counts):
    """One plain line per event that matters, for logs and pipes."""

    def __init__(self, stream: TextIO | None = None) -> None:
        super().__init__()
        self.stream = stream or sys.stderr

    def _print(self, text: str) -> None:
        print(f"recon batch: {text}", file=self.stream, flush=True)

    def begin(self, names, skipped) -> None:
        super().begin(names, skipped)
        self._print(f"{len(names)} scans, {len(skipped)} unchanged since the last run, {len(names) - len(skipped)} to run")

    def start(self, name: str, attempt: int) -> None:
        with self.lock:
            self.running[name] = (attempt, time.monotonic())
            if attempt > 1:
                self._print(f"retry   {name}: attempt {attempt}")

    def finish(self, name: str, row: dict[str, Any]) -> None:
        with self.lock:
            self._record(name, row)
            self._print(f"[{self.finished}/{self.to_run}] {_row_line(name, row)}; ETA {format_duration(self.eta())}")

    def end(self, totals: dict[str, Any]) -> None:
        self._print(
            f"done: {totals['ok']} ok, {totals['failed']} failed, {totals['skipped']} unchanged in "
            f"{format_duration(totals['seconds'])}" + (" (interrupted)" if totals.get("interrupted") else "")
        )


class LiveProgress(_Counts):
    """A live block at the bottom of the terminal: a line per running scan and an overall line."""

    def __init__(self, stream: TextIO | None = None, interval: float = 0.5) -> None:
        super().__init__()
        self.stream = stream or sys.stderr
        self.interval = interval
        self._drawn = 0
        self._stop = threading.Event()
        self._ticker: threading.Thread | None = None

    def _draw(self, permanent: list[str] = ()) -> None:
        with self.lock:
            now = time.monotonic()
            out = []
            if self._drawn:
                out.append(f"\x1b[{self._drawn}F\x1b[J")  # back to the block's first line, clear below
            out.extend(line + "\n" for line in permanent)
            block = [
                f"  running {name}" + (f" (attempt {attempt})" if attempt > 1 else "") + f"  {format_duration(now - t)}"
                for name, (attempt, t) in sorted(self.running.items())
            ]
            block.append(self.overall())
            out.extend(line + "\n" for line in block)
            self._drawn = len(block)
            self.stream.write("".join(out))
            self.stream.flush()

    def _tick(self) -> None:
        while not self._stop.wait(self.interval):
            self._draw()

    def begin(self, names, skipped) -> None:
        super().begin(names, skipped)
        self._draw([f"recon batch: {len(names)} scans, {len(skipped)} unchanged, {len(names) - len(skipped)} to run"])
        self._ticker = threading.Thread(target=self._tick, name="recon-progress", daemon=True)
        self._ticker.start()

    def start(self, name: str, attempt: int) -> None:
        with self.lock:
            self.running[name] = (attempt, time.monotonic())
        self._draw()

    def finish(self, name: str, row: dict[str, Any]) -> None:
        with self.lock:
            self._record(name, row)
            self._draw([_row_line(name, row)])

    def end(self, totals: dict[str, Any]) -> None:
        self._stop.set()
        if self._ticker is not None:
            self._ticker.join()
        with self.lock:
            self.running.clear()
            self._draw()
            self.stream.write(
                f"recon batch: done: {totals['ok']} ok, {totals['failed']} failed, {totals['skipped']} unchanged in "
                f"{format_duration(totals['seconds'])}" + (" (interrupted)\n" if totals.get("interrupted") else "\n")
            )
            self.stream.flush()


def make_progress(stream: TextIO | None = None):
    """:class:`LiveProgress` on a terminal, :class:`LogProgress` otherwise."""
    stream = stream or sys.stderr
    isatty = getattr(stream, "isatty", None)
    return LiveProgress(stream) if isatty is not None and isatty() else LogProgress(stream)
