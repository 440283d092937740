"""Progress of a long command as its output can show it: a bar that rewrites itself on a
terminal; one line per finished stage, with its seconds, anywhere else (a log file, CI, a pipe);
nothing when asked to be quiet."""

from __future__ import annotations

import sys
import time
from typing import TextIO

__all__ = ["StageProgress"]

MODES = ("bar", "lines", "quiet")


class StageProgress:
    """Reports the stages of command ``name`` to ``stream`` (default stderr): call
    :meth:`stage` as each one starts, :meth:`close` (or leave the ``with`` block) at the end.
    ``mode``: "bar", "lines" or "quiet"; None: a bar on a terminal, lines otherwise."""

    def __init__(self, name: str, mode: str | None = None, stream: TextIO | None = None):
        self.name, self.stream = name, stream or sys.stderr
        isatty = getattr(self.stream, "isatty", lambda: False)()
        self.mode = mode or ("bar" if isatty else "lines")
        if self.mode not in MODES:
            raise ValueError(f"progress mode {self.mode!r}: one of {', '.join(MODES)}")
        self._current: tuple[str, float] | None = None
        self._bar = None
        if self.mode == "bar":
            from tqdm import tqdm

            self._bar = tqdm(desc=name, bar_format="{desc}", file=self.stream)

    def stage(self, text: str) -> None:
        """Stage ``text`` starts (the one before it has ended)."""
        self._finish()
        self._current = (text, time.perf_counter())
        if self._bar is not None:
            self._bar.set_description_str(f"{self.name}: {text}")

    def note(self, text: str) -> None:
        """A line the user should read (not a stage; the stage before it has ended): printed
        unless quiet."""
        self._finish()
        if self._bar is not None:
            self._bar.write(f"{self.name}: {text}", file=self.stream)
        elif self.mode == "lines":
            print(f"{self.name}: {text}", file=self.stream, flush=True)

    def close(self) -> None:
        self._finish()
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def _finish(self) -> None:
        if self._current is not None and self.mode == "lines":
            text, start = self._current
            print(f"{self.name}: {text} ({time.perf_counter() - start:.2f} s)", file=self.stream,
                  flush=True)
        self._current = None

    def __enter__(self) -> "StageProgress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
