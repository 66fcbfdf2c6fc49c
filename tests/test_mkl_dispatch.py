"""MKL's kernel choice on non-Intel CPUs (parmslab.fem.mkl_dispatch)."""

from __future__ import annotations

import ctypes
import json
import os
import shutil
import subprocess
import sys

import pytest

from parmslab.fem import linalg
from parmslab.fem import mkl_dispatch as md

needs_cc = pytest.mark.skipif(not (shutil.which("cc") or shutil.which("gcc")), reason="no C compiler")


@needs_cc
def test_built_library_answers_that_the_cpu_is_intel(tmp_path):
    path = md.build(tmp_path / md.LIBNAME)
    lib = ctypes.CDLL(str(path))            # local scope: this process's MKL is not affected
    get = lib.mkl_serv_get_cpu_true
    get.restype = ctypes.c_void_p
    answer = ctypes.CFUNCTYPE(ctypes.c_int)(get())
    assert answer() == 1


def test_build_without_a_compiler_says_so(tmp_path, monkeypatch):
    monkeypatch.setattr(md.shutil, "which", lambda name: None)
    monkeypatch.delenv("CC", raising=False)
    with pytest.raises(RuntimeError, match="no C compiler"):
        md.build(tmp_path / md.LIBNAME)


@pytest.mark.parametrize("vendor, flags, env, version, reason", [
    ("AuthenticAMD", {"avx2", "fma", "sse2"}, None, "2026.2.2", None),
    ("AuthenticAMD", {"avx2", "fma"}, "0", "2026.2.2", md.REASONS[1]),
    ("GenuineIntel", {"avx2", "fma"}, None, "2026.2.2", md.REASONS[3]),
    ("AuthenticAMD", {"avx", "sse4_2"}, None, "2026.2.2", md.REASONS[4]),
    ("HygonGenuine", {"avx2", "fma"}, "1", "2026.2.2", None),
    ("AuthenticAMD", {"avx2", "fma"}, None, "2031.0.0", md.REASONS[8]),     # an MKL it was not checked on
    ("AuthenticAMD", {"avx2", "fma"}, None, None, md.REASONS[8]),
    ("AuthenticAMD", {"avx2", "fma"}, "1", "2031.0.0", None),               # ... unless forced
])
def test_wanted_only_on_non_intel_cpus_with_avx2_and_fma(monkeypatch, vendor, flags, env, version, reason):
    monkeypatch.setattr(md, "_cpuinfo", lambda: (vendor, flags))
    monkeypatch.setattr(md, "mkl_version", lambda: version)
    monkeypatch.setattr(md.sys, "platform", "linux")
    monkeypatch.setattr(md.platform, "machine", lambda: "x86_64")
    if env is None:
        monkeypatch.delenv(md.ENV, raising=False)
    else:
        monkeypatch.setenv(md.ENV, env)
    assert md.wanted() == reason


def test_status_reports_a_known_reason_and_kernels():
    s = md.status()
    assert s["reason"] in md.REASONS
    assert s["active"] == (s["reason"] == "enabled")
    if linalg.HAVE_PARDISO:
        assert s["kernels"] in ("def", "avx2", "avx512", "mc3", "avx10", None)


_PROBE = r"""
import json, numpy as np, scipy.sparse as sp
from parmslab.fem import linalg, mkl_dispatch as md
rng = np.random.default_rng(3)
n = 400
A = sp.random(n, n, density=0.02, random_state=4)
K = (A @ A.T + sp.identity(n) * 0.5).tocsr()
x = linalg.Factoriser(backend="pardiso").factor(K)(rng.standard_normal(n))
print(json.dumps({"status": md.status(), "x": x.tolist()}))
"""


def _probe(env_value: str) -> dict:
    env = dict(os.environ, **{md.ENV: env_value})
    out = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True,
                         check=True, timeout=300)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not linalg.HAVE_PARDISO, reason="no PARDISO (pypardiso)")
@pytest.mark.skipif(md.wanted() is not None or md.library_path() is None,
                    reason="this machine does not use the dispatch library (Intel CPU, or not built)")
def test_dispatch_library_switches_mkl_to_the_cpus_kernels_with_the_same_answers():
    on, off = _probe("1"), _probe("0")
    assert on["status"]["active"] and on["status"]["kernels"] not in (None, "def")
    assert not off["status"]["active"] and off["status"]["kernels"] == "def"
    import numpy as np
    a, b = np.array(on["x"]), np.array(off["x"])
    assert np.max(np.abs(a - b)) <= 1e-10 * np.max(np.abs(b))
