"""The command lines: bad input is one line ``prog: error: ...`` with exit status 2 (no
traceback), and nothing is written for a refused call."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _run(args, cwd):
    return subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, cwd=cwd, timeout=300,
                          env={**__import__("os").environ, "PARMSLAB_SOLVER_THREADS": "1"})


@pytest.mark.parametrize("args,msg", [
    (["parmslab.dataset", "generate", "--n", "-1", "--out", "OUT"], "n_samples must be an integer >= 1, got -1"),
    (["parmslab.dataset", "generate", "--n", "4", "--seed", "-5", "--out", "OUT"], "seed must be an integer >= 0"),
    (["parmslab.dataset", "info", "OUT"], "no complete dataset chunks in"),
    (["parmslab.targets", "--spacing", "-1", "--out", "OUT"], "spacing must be > 0 mm"),
    (["parmslab.targets", "--spacing", "1e-6", "--out", "OUT"], "spacing must be >= 0.033 mm"),
    (["parmslab.strip_bench", "--seed", "-1", "--out", "OUT"], "seed must be an integer >= 0, got -1"),
    (["parmslab.strip_bench", "--response", "missing.csv", "--out", "OUT"], "response: no file missing.csv"),
    (["parmslab.models", "standin", "--n", "0", "--out", "OUT"], "--n must be >= 1 samples"),
    (["parmslab.models", "evaluate", "--data", "OUT", "--models", "OUT"], "error:"),
    (["parmslab.models", "spread", "--samples", "-1", "--out", "OUT"], "--samples must be >= 1, got -1"),
    (["parmslab.models", "spread", "--eps", "nan", "--out", "OUT"], "--eps must be a finite voltage step > 0 V"),
    (["parmslab.device.simavr", "--seconds", "-1"], "--seconds must be a time > 0 s"),
    (["parmslab.models", "train", "--threads", "-3", "--out", "OUT"], "argument --threads: must be >= 1, got -3"),
    (["parmslab.models", "spread", "--threads", "0", "--out", "OUT"], "argument --threads: must be >= 1, got 0"),
    (["parmslab.fem.mkl", "--bogus"], "unrecognized arguments: --bogus"),
])
def test_bad_input_is_one_line_and_exit_status_2_and_writes_nothing(tmp_path, args, msg):
    out = tmp_path / "out"
    r = _run([a.replace("OUT", str(out)) for a in args], tmp_path)
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert "Traceback" not in r.stderr, r.stderr[-2000:]
    line = r.stderr.strip().splitlines()[-1]
    # (argparse's own errors name the sub-command: "python -m parmslab.models train: error: ...")
    assert line.startswith(f"python -m {args[0]}") and ": error: " in line and msg in line, r.stderr
    assert not out.exists()
