"""Checks of single config values that more than one part of the harness reads.

Hydra parses ``1``, ``maybe`` or ``2e-2`` by their look, so a wrong type or range would
otherwise reach the training loop and fail far from the option, or not fail at all.
"""

from __future__ import annotations


def require_bool(name: str, value, meaning: str) -> bool:
    """``value`` of the boolean option ``name``, or an error naming it and ``meaning``
    (what true and false do): hydra reads ``1`` or ``maybe`` as an int or a string."""
    if not isinstance(value, bool):
        raise ValueError(f"{name}={value!r}: expected {meaning}.")
    return value


def require_count(name: str, value, minimum: int, meaning: str) -> int:
    """``value`` of the integer option ``name``, at least ``minimum``, or an error
    naming it and ``meaning`` (what it counts): hydra reads ``2.5`` as a float and
    ``true`` as a bool."""
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(
            f"{name}={value!r}: expected an integer >= {minimum}, {meaning}."
        )
    return value


def require_unit_interval(name: str, value, meaning: str) -> float:
    """``value`` of the option ``name``, a number in [0, 1], or an error naming it and
    ``meaning`` (what the number does): hydra reads ``true`` as a bool, ``half`` as a
    string."""
    is_number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not (is_number and 0 <= value <= 1):
        raise ValueError(f"{name}={value!r}: expected a number in [0, 1], {meaning}.")
    return value


def require_polyak_rate(name: str, value, moves: str) -> float:
    """``value`` of the Polyak rate ``name`` (``target <- target + rate (online -
    target)``), or an error naming it and what ``moves``: 0 would freeze the target at its
    initial copy for the whole run, and a rate above 1 overshoots and diverges, both
    without a word."""
    is_number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not (is_number and 0 < value <= 1):
        raise ValueError(
            f"{name}={value!r}: expected a Polyak rate in (0, 1], the share of the way "
            f"{moves} each update (e.g. 0.005; 1 is a copy every update)."
        )
    return float(value)
