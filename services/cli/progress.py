"""A progress bar on stderr for the long commands, drawn only when stderr is a terminal.

A small bar of our own rather than a dependency: one line, redrawn in place at most ten times a
second, erased when done, so logs and pipes get nothing but the commands' own lines.
"""

from __future__ import annotations

import shutil
import sys
import time
from typing import TextIO

REDRAW_S = 0.1


class Bar:
    """``with Bar("track side") as bar: bar.update(0.4)``; a no-op unless ``stream`` is a TTY.

    Parameters
    ----------
    label : str
        What is being done, shown before the bar.
    stream : text stream
        Where to draw (standard error by default).
    """

    def __init__(self, label: str, stream: TextIO | None = None) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.label = label
        self.enabled = _is_terminal(self.stream)
        self._fraction = 0.0
        self._drawn = 0.0

    def __enter__(self) -> Bar:
        self._draw()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def update(self, fraction: float, label: str | None = None) -> None:
        """Show ``fraction`` (0–1) done, and a new ``label`` if given."""
        self._fraction = min(max(float(fraction), 0.0), 1.0)
        changed = label is not None and label != self.label
        if label is not None:
            self.label = label
        if changed or time.monotonic() - self._drawn >= REDRAW_S:
            self._draw()

    def close(self) -> None:
        """Erase the bar."""
        if self.enabled:
            self.stream.write("\r\x1b[2K")
            self.stream.flush()
            self.enabled = False

    def _draw(self) -> None:
        if not self.enabled:
            return
        self._drawn = time.monotonic()
        columns = shutil.get_terminal_size((80, 24)).columns
        percent = f"{100 * self._fraction:3.0f}%"
        label = self.label[: max(columns // 3, 10)]
        width = max(columns - len(label) - len(percent) - 5, 10)
        filled = round(width * self._fraction)
        self.stream.write(f"\r{label} [{'#' * filled}{'.' * (width - filled)}] {percent}")
        self.stream.flush()


def _is_terminal(stream: TextIO) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False
