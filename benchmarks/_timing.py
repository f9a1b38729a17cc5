"""Helpers shared by the benchmark scripts: burn-in, alternating repeats, medians, tables."""

from __future__ import annotations

import statistics
import time
from pathlib import Path
from typing import Callable


def time_call(
    fn: Callable[[], object],
    *,
    calls: int,
    burn_in: int = 3,
    synchronize: Callable[[], None] | None = None,
) -> float:
    """Seconds per call of ``fn``, averaged over ``calls`` calls after ``burn_in`` calls.

    ``synchronize`` (e.g. ``torch.cuda.synchronize``) waits for work queued on a device,
    before the clock starts and before it stops: GPU calls return before their kernels end.
    """
    sync = synchronize or (lambda: None)
    for _ in range(burn_in):
        fn()
    sync()
    start = time.perf_counter()
    for _ in range(calls):
        fn()
    sync()
    return (time.perf_counter() - start) / calls


def median_alternating(
    fns: dict[str, Callable[[], object]],
    *,
    repeats: int,
    calls: int,
    burn_in: int = 3,
    synchronize: Callable[[], None] | None = None,
) -> dict[str, float]:
    """Median seconds per call of each function, the functions alternating every repeat.

    Alternating spreads machine noise (other processes, frequency changes) evenly over the
    candidates, so their ratio is meaningful even on a shared machine.
    """
    samples: dict[str, list[float]] = {name: [] for name in fns}
    for name, fn in fns.items():  # burn-in (and compilation) before any timing
        time_call(fn, calls=1, burn_in=burn_in, synchronize=synchronize)
    for _ in range(repeats):
        for name, fn in fns.items():
            samples[name].append(
                time_call(fn, calls=calls, burn_in=0, synchronize=synchronize)
            )
    return {name: statistics.median(values) for name, values in samples.items()}


def emit_table(lines: list[str], out: Path | None) -> None:
    """Print the markdown table and, if ``out`` is given, write it there."""
    table = "\n".join(lines)
    print(table)
    if out:
        out.write_text(table + "\n")
