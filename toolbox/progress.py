"""Progress on stderr, the one way the tail-* tools show it (training epochs, tail-sim run's
episodes, tail-demos' expert and render counts).

On a terminal: tqdm bars, and the tool's lines written above them. Off a terminal (a log
file, a pipe): no bar is redrawn; the tool's lines as they come, and, where the tool keeps
a status line, that line at most once per `every_s` seconds. A bar made with `in_logs=True`
(a training epoch) still writes its own line off a terminal, at that same pace.
"""
from __future__ import annotations

import sys
import time
from typing import Callable


class Progress:
    def __init__(self, enabled: bool = True, status: Callable[[], str] | None = None, every_s: float = 30.0):
        self.enabled, self.status, self.every_s = enabled, status, every_s
        self.tty = sys.stderr.isatty()
        self.bars: list = []
        self.last_line = time.monotonic()

    def bar(self, total: int, desc: str, unit: str = "it", position: int | None = None, leave: bool = True,
            in_logs: bool = False):
        """A tqdm bar, shown on a terminal (and in logs with in_logs), else a silent one."""
        from tqdm import tqdm

        shown = self.enabled and (self.tty or in_logs)
        b = tqdm(total=total, desc=desc, unit=unit, position=position, leave=leave, file=sys.stderr,
                 disable=not shown, dynamic_ncols=True, mininterval=0.1 if self.tty else self.every_s)
        self.bars.append(b)
        return b

    def say(self, line: str) -> None:
        """One line: above the bars on a terminal, as it is elsewhere."""
        if not self.enabled:
            return
        from tqdm import tqdm

        tqdm.write(line, file=sys.stderr)
        self.last_line = time.monotonic()

    def tick(self) -> None:
        """Off a terminal, the status line when `every_s` have passed since the last line."""
        if self.status is not None and not self.tty and time.monotonic() - self.last_line >= self.every_s:
            self.say(self.status())

    def close(self) -> None:
        for b in self.bars:
            b.close()
        self.bars = []
