"""Progress on stderr: a tqdm bar on a terminal, a plain line every few percent otherwise.

A redirected stderr (CI, ``handbench demo > log 2>&1``) gets one line per
:data:`LOG_STEP_PERCENT` of the work instead of a bar's thousands of carriage-return updates::

    hands2017 train: 40% (800/2000 frame, 9.8 s, 81.6 frame/s)
"""

from __future__ import annotations

import sys
import time

#: A redirected stderr gets a line each time the work passes a multiple of this percentage.
LOG_STEP_PERCENT = 10


def progress_bar(
    iterable=None,
    *,
    total: int | None = None,
    desc: str = "",
    unit: str = "it",
    initial: int = 0,
    disable: bool = False,
    leave: bool = True,
):
    """A progress bar on stderr: tqdm when stderr is a terminal, else :class:`LogProgress`.

    Args:
        iterable: wrap this (as ``tqdm(iterable)``), or None and call ``update``.
        total: units of work (default ``len(iterable)`` when it has one).
        desc, unit: the label and the unit (``frame``, ``step``).
        initial: units already done (a resumed job).
        disable: no output at all.
        leave: keep the finished bar on a terminal (logs always keep their lines).

    Returns:
        An object with tqdm's ``update``, ``set_postfix``, ``close``, iteration and ``with``.
    """
    if total is None and iterable is not None and hasattr(iterable, "__len__"):
        total = len(iterable)
    if disable or sys.stderr.isatty():
        from tqdm import tqdm

        return tqdm(
            iterable,
            total=total,
            desc=desc,
            unit=unit,
            initial=initial,
            disable=disable,
            leave=leave,
            dynamic_ncols=True,
        )
    return LogProgress(iterable, total=total, desc=desc, unit=unit, initial=initial)


class LogProgress:
    """Progress for logs: a line on stderr each :data:`LOG_STEP_PERCENT` percent, and at the end.

    Without a ``total`` it writes only the final line.
    """

    def __init__(self, iterable=None, *, total=None, desc="", unit="it", initial=0):
        self.iterable = iterable
        self.total = total
        self.desc = desc
        self.unit = unit
        self.n = int(initial)
        self._start_n = self.n
        self._t0 = time.perf_counter()
        self._logged = self._step()
        self._postfix = ""
        self._closed = False

    def _step(self) -> int:
        if not self.total:
            return 0
        return int(100 * self.n / self.total) // LOG_STEP_PERCENT

    def _line(self) -> str:
        seconds = time.perf_counter() - self._t0
        rate = (self.n - self._start_n) / seconds if seconds > 0 else 0.0
        if self.total:
            done = f"{100 * self.n / self.total:.0f}% ({self.n}/{self.total}"
        else:
            done = f"({self.n}"
        label = f"{self.desc}: " if self.desc else ""
        return (
            f"{label}{done} {self.unit}, {seconds:.1f} s, {rate:.1f} {self.unit}/s){self._postfix}"
        )

    def update(self, n: int = 1) -> None:
        self.n += n
        step = self._step()
        if step > self._logged and self.n < (self.total or 0):
            self._logged = step
            print(self._line(), file=sys.stderr, flush=True)

    def set_postfix(self, **values) -> None:
        self._postfix = " " + ", ".join(f"{k}={v}" for k, v in values.items())

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            print(self._line(), file=sys.stderr, flush=True)

    def __iter__(self):
        for item in self.iterable:
            yield item
            self.update(1)
        self.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


__all__ = ["LOG_STEP_PERCENT", "LogProgress", "progress_bar"]
