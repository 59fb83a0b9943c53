"""Progress of long jobs on stderr: one helper for every command.

A tqdm bar when stderr is a terminal, one plain line per step otherwise (a log
file or CI shows what the job is doing and how far it got), nothing with
``quiet``. Progress never goes to stdout, which holds the result table.

Library code does not print: a long loop calls `report_step` after each
iteration, which updates the `Progress` the command entered (``with
Progress(...)``) and does nothing otherwise, so a notebook user sees nothing
unless they ask for it.

Examples
--------
>>> with Progress("ipmc tune position", total=3, unit="iteration", quiet=True) as bar:
...     for k in range(3):
...         bar.update(f"J = {k:.3g}")
"""

from __future__ import annotations

import contextvars
import sys
import time
from typing import IO, Any

__all__ = ["Progress", "report_step"]

_CURRENT: contextvars.ContextVar["Progress | None"] = contextvars.ContextVar("ipmc_progress", default=None)


def report_step(message: str = "", steps: int = 1) -> None:
    """Tell the active `Progress` (if any) that a step finished; a no-op outside ``with Progress(...)``.

    Parameters
    ----------
    message : str
        Status of the step (``"IFT iteration 3: J = 2.1e-10"``).
    steps : int
        Number of steps it counts for.
    """
    active = _CURRENT.get()
    if active is not None:
        active.update(message, steps)


class Progress:
    """Report the steps (iterations or stages) of one long job on stderr.

    Parameters
    ----------
    desc : str
        What is running (``"ipmc design pump"``); starts every line.
    total : int, optional
        Number of steps when known (shown as ``k/total``).
    unit : str
        Name of one step (``"iteration"``, ``"stage"``).
    quiet : bool
        Report nothing (``--quiet``).
    stream : file, optional
        Where to write (default ``sys.stderr``, looked up at construction so a
        test's capture sees it).
    bar : bool, optional
        Force (True) or refuse (False) the tqdm bar; default: a bar exactly
        when ``stream`` is a terminal and tqdm is installed.
    """

    def __init__(self, desc: str, total: int | None = None, unit: str = "step", *, quiet: bool = False,
                 stream: IO[str] | None = None, bar: bool | None = None) -> None:
        self.desc = desc
        self.total = total
        self.unit = unit
        self.quiet = bool(quiet)
        self.stream = sys.stderr if stream is None else stream
        self.count = 0
        self._t0 = time.perf_counter()
        self._bar: Any = None
        self._token: contextvars.Token | None = None
        if self.quiet:
            return
        if bar is None:
            isatty = getattr(self.stream, "isatty", None)
            bar = bool(isatty and isatty())
        if bar:
            try:
                from tqdm.auto import tqdm
            except ImportError:  # tqdm is optional: fall back to lines
                tqdm = None
            if tqdm is not None:
                self._bar = tqdm(total=total, desc=desc, unit=unit, file=self.stream, leave=False)

    def update(self, message: str = "", steps: int = 1) -> None:
        """Record ``steps`` finished steps, with a short status ``message`` (cost, stage name).

        Parameters
        ----------
        message : str
            Status of the step just finished, in human units.
        steps : int
            Number of steps it counts for.
        """
        self.count += int(steps)
        if self.quiet:
            return
        if self._bar is not None:
            self._bar.update(int(steps))
            if message:
                self._bar.set_postfix_str(message, refresh=True)
            return
        of = f"/{self.total}" if self.total is not None else ""
        elapsed = time.perf_counter() - self._t0
        tail = f": {message}" if message else ""
        print(f"{self.desc}: {self.unit} {self.count}{of} ({elapsed:.1f} s){tail}", file=self.stream, flush=True)

    def close(self) -> None:
        """End the report (removes the bar; lines need no closing) and stop receiving `report_step`."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        if self._token is not None:
            _CURRENT.reset(self._token)
            self._token = None

    def __enter__(self) -> "Progress":
        self._token = _CURRENT.set(self)  # report_step in library code now reaches this report
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
