"""Input checks shared by the modules: one clear line naming the field, its unit and its range."""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def real(name: str, value: Any, unit: str = "", lo: float | None = None, hi: float | None = None, *,
         lo_open: bool = False, hi_open: bool = False) -> float:
    """``value`` as a finite float in ``[lo, hi]`` (open ends with ``lo_open`` / ``hi_open``).

    Accepts Python and NumPy real scalars (and 0-d arrays); refuses bools, strings, sequences
    and arrays with a TypeError, and NaN, inf or a value out of range with a ValueError, each
    naming the field.

    Examples
    --------
    >>> real("dwell", np.float32(1.5), "s", 0.001, 3600)
    1.5
    >>> real("beta", "a", "1/V", 0, 1)
    Traceback (most recent call last):
    ...
    TypeError: beta must be a number (1/V), got str 'a'
    """
    u = f" {unit}" if unit else ""
    if isinstance(value, (bool, np.bool_)) or not (
            isinstance(value, (int, float, np.integer, np.floating))
            or (isinstance(value, np.ndarray) and value.ndim == 0 and value.dtype.kind in "iuf")):
        raise TypeError(f"{name} must be a number{f' ({unit})' if unit else ''}, got {type(value).__name__} {value!r}")
    v = float(value)
    bad = not math.isfinite(v)
    if lo is not None and (v < lo or (lo_open and v == lo)):
        bad = True
    if hi is not None and (v > hi or (hi_open and v == hi)):
        bad = True
    if bad:
        if lo is not None and hi is not None:
            rng = f"in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}{u}"
        elif lo is not None:
            rng = f"{'>' if lo_open else '>='} {lo:g}{u}"
        elif hi is not None:
            rng = f"{'<' if hi_open else '<='} {hi:g}{u}"
        else:
            rng = f"finite{u}"
        raise ValueError(f"{name} must be {rng}, got {value!r}")
    return v


def integer(name: str, value: Any, lo: int, *, none: bool = False) -> int | None:
    """``value`` as an int >= ``lo`` (None passes with ``none``); ValueError naming the field
    for bools, floats, strings and smaller values.

    Examples
    --------
    >>> integer("chunk", np.int64(10), 1)
    10
    >>> integer("seed", -1, 0)
    Traceback (most recent call last):
    ...
    ValueError: seed must be an integer >= 0, got -1
    """
    if none and value is None:
        return None
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or value < lo:
        raise ValueError(f"{name} must be an integer >= {lo}{' or None' if none else ''}, got {value!r}")
    return int(value)


def real_array(name: str, value: Any, unit: str = "") -> np.ndarray:
    """``value`` as a float array; TypeError naming the field for anything that is not real
    numbers (strings, None, ragged lists, complex values, whose imaginary part NumPy would
    drop with only a warning). Shape and range are the caller's to check.

    Examples
    --------
    >>> real_array("V", [[0.5, -1]], "V").dtype
    dtype('float64')
    >>> real_array("target", np.zeros(4) + 1j, "mm")
    Traceback (most recent call last):
    ...
    TypeError: target must be real numbers (mm), got complex values
    """
    u = f" ({unit})" if unit else ""
    try:
        a0 = np.asarray(value)
    except (TypeError, ValueError):
        a0 = None
    if a0 is not None and a0.dtype.kind == "c":
        raise TypeError(f"{name} must be real numbers{u}, got complex values")
    try:
        return np.asarray(value if a0 is None else a0, dtype=float)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be an array of numbers{u}") from None


def arg_int(lo: int, hi: int | None = None):
    """An argparse ``type=`` for an integer in [lo, hi] (hi None: no upper limit): a bad value
    ends as argparse's own one-line error, ``argument --threads: must be >= 1, got -3``.

    Examples
    --------
    >>> import argparse
    >>> p = argparse.ArgumentParser(prog="demo")
    >>> _ = p.add_argument("--threads", type=arg_int(1), default=1)
    >>> p.parse_args(["--threads", "2"]).threads
    2
    >>> arg_int(1)("0")
    Traceback (most recent call last):
    ...
    argparse.ArgumentTypeError: must be >= 1, got 0
    """
    import argparse

    def parse(text: str) -> int:
        try:
            v = int(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
        if v < lo or (hi is not None and v > hi):
            raise argparse.ArgumentTypeError(f"must be >= {lo}, got {v}" if hi is None
                                             else f"must be in [{lo}, {hi}], got {v}")
        return v
    parse.__name__ = "int"
    return parse


def cli(prog: str):
    """Decorator for a command line's ``main(argv) -> int``: bad input ends as argparse's own
    errors do, one line ``prog: error: message`` on stderr and exit status 2, not a traceback.

    Caught: ValueError and TypeError (the package's input checks, which name the field and
    its range), OSError (a missing, unreadable or wrong kind of file) and ``SystemExit(message)``
    (a command's own check of its options; Python would print the bare message with status 1). Anything else is a
    bug or a genuine failure and keeps its traceback; ``PARMSLAB_DEBUG=1`` keeps it for these too.

    Examples
    --------
    >>> @cli("python -m demo")
    ... def main(argv=None):
    ...     raise ValueError("n must be >= 1, got 0")
    >>> main([])
    2
    >>> @cli("python -m demo")
    ... def main2(argv=None):
    ...     raise SystemExit("--patience must be >= 1, got 0")
    >>> main2([])
    2
    """
    import functools
    import os
    import sys

    def wrap(main):
        @functools.wraps(main)
        def run(argv=None) -> int:
            try:
                return main(argv)
            except SystemExit as e:
                if not isinstance(e.code, str) or os.environ.get("PARMSLAB_DEBUG"):
                    raise         # argparse's own exits (already printed) and exit statuses pass through
                print(f"{prog}: error: {' '.join(e.code.split())}", file=sys.stderr)
                return 2
            except (ValueError, TypeError, OSError) as e:
                if os.environ.get("PARMSLAB_DEBUG"):
                    raise
                msg = " ".join(str(e).split()) or type(e).__name__
                print(f"{prog}: error: {msg}", file=sys.stderr)
                return 2
        return run
    return wrap
