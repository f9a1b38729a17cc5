"""Helpers shared by the benchmark scripts: burn-in, alternating repeats, medians, tables."""

from __future__ import annotations

import statistics
import time
from pathlib import Path
from typing import Callable


def time_call(fn: Callable[[], object], *, calls: int, burn_in: int = 3) -> float:
    """Seconds per call of ``fn``, averaged over ``calls`` calls after ``burn_in`` calls."""
    for _ in range(burn_in):
        fn()
    start = time.perf_counter()
    for _ in range(calls):
        fn()
    return (time.perf_counter() - start) / calls


def median_alternating(
    fns: dict[str, Callable[[], object]], *, repeats: int, calls: int
) -> dict[str, float]:
    """Median seconds per call of each function, the functions alternating every repeat.

    Alternating spreads machine noise (other processes, frequency changes) evenly over the
    candidates, so their ratio is meaningful even on a shared machine.
    """
    samples: dict[str, list[float]] = {name: [] for name in fns}
    for name, fn in fns.items():  # burn-in (and compilation) before any timing
        time_call(fn, calls=1, burn_in=3)
    for _ in range(repeats):
        for name, fn in fns.items():
            samples[name].append(time_call(fn, calls=calls, burn_in=0))
    return {name: statistics.median(values) for name, values in samples.items()}


def emit_table(lines: list[str], out: Path | None) -> None:
    """Print the markdown table and, if ``out`` is given, write it there."""
    table = "\n".join(lines)
    print(table)
    if out:
        out.write_text(table + "\n")
