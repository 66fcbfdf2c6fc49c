"""FEM datasets: voltage sampling, resumable chunked generation, HDF5 storage, loader, CLI.

A dataset is a directory of HDF5 chunk files ``chunk_NNNNN.h5`` plus
``manifest.json`` (the provenance: sampler, seed, geometry, laminate, beta,
mesh, load path, code version, command). Sample ``i``'s voltages depend only on
``(sampler, seed, i)``, and chunk ``c`` holds samples ``c*chunk .. (c+1)*chunk-1``;
a chunk is written to a temporary file and renamed when complete, so a killed run
resumes (same command) with no sample lost or repeated. Sample ``i`` belongs to
the test split when ``i % 6 == 5`` (5 train : 1 test, stable under resumption).

Every sample is solved by :func:`parmslab.fem.solve_sheet` ramped from flat (the
load path of the paper's Abaqus runs); its stability (smallest eigenvalue of the
constrained Hessian) and branch are stored with it.

CLI::

    python -m parmslab.dataset generate --n 6000 --sampler paper --seed 0 \\
        --workers 2 --chunk 10 --gap-elements 2 --out data/dataset   # data/dataset's mesh
    python -m parmslab.dataset info data/dataset
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import json
import math
import os
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from . import __version__
from .checks import arg_int, cli, integer, real
from .geometry import ArrayGeometry
from .laminate import DEFAULT_BETA, Laminate

Array = NDArray[np.float64]
SAMPLERS = ("paper", "uniform", "sobol")
TEST_EVERY = 6
PAPER_LEVELS = np.round(np.arange(-1.0, 1.0 + 1e-9, 0.05), 2)   # -1, -0.95, ..., 1 (41 levels)


# ------------------------------------------------------------------ sampling
def sample_voltages(n: int, sampler: str = "paper", seed: int = 0, geometry: ArrayGeometry = ArrayGeometry(),
                    start: int = 0) -> Array:
    """Voltages of samples ``start .. start+n-1``, shape (n, rows, cols), V in [-1, 1].

    Parameters
    ----------
    n : int
        Number of samples, >= 0.
    sampler : {"paper", "uniform", "sobol"}
        "paper": each pixel drawn from -1, -0.95, ..., 1 (the paper's dataset);
        "uniform": continuous uniform in [-1, 1]; "sobol": scrambled Sobol points in [-1, 1]^N
        (sample i is point i of the sequence; a dataset of 2^m samples has its balance properties).
    seed : int
        Seed; sample ``i`` depends only on (sampler, seed, i).
    """
    if sampler not in SAMPLERS:
        raise ValueError(f"sampler must be one of {SAMPLERS}, got {sampler!r}")
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
        raise ValueError(f"n must be an integer >= 0, got {n!r}")
    d = geometry.n_pixels
    if sampler == "sobol":
        from scipy.stats import qmc
        eng = qmc.Sobol(d=d, scramble=True, seed=seed)
        if start:
            eng.fast_forward(start)
        # sample i is point i of one scrambled sequence, drawn a chunk at a time: SciPy warns that
        # a draw of n != 2^m points is unbalanced, but the balance that matters is the whole
        # dataset's (a prefix of 2^m points), so the per-draw warning is dropped
        import warnings
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="The balance properties of Sobol", category=UserWarning)
            u = eng.random(n) if n else np.zeros((0, d))
        return (2 * u - 1).reshape(n, *geometry.shape)
    out = np.empty((n, d))
    for k in range(n):
        rng = np.random.default_rng([seed, start + k, SAMPLERS.index(sampler)])
        if sampler == "paper":
            out[k] = rng.choice(PAPER_LEVELS, size=d)
        else:
            out[k] = rng.uniform(-1.0, 1.0, size=d)
    return out.reshape(n, *geometry.shape)


# ---------------------------------------------------------------- provenance
def _git_commit() -> str:
    try:
        root = Path(__file__).resolve().parent.parent
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                              timeout=5).stdout.strip() or "unknown"
    except Exception:  # pragma: no cover
        return "unknown"


@dataclass(frozen=True)
class DatasetSpec:
    """What a dataset is made of (stored as its manifest).

    Examples
    --------
    >>> DatasetSpec(n_samples=12).n_chunks
    2
    """

    n_samples: int
    sampler: str = "paper"
    seed: int = 0
    chunk: int = 10
    grid: int = 20
    geometry: ArrayGeometry = ArrayGeometry()
    beta: float = DEFAULT_BETA
    h: float | None = None
    blockers: bool = True
    #: the FEM discretisation (``solve_sheet(element=...)``): "triangle" (data/dataset) or "spline"
    element: str = "triangle"
    #: the triangle shell's membrane strain (``solve_sheet(membrane=...)``; None: the solver's
    #: default, :data:`parmslab.fem.shell.DEFAULT_MEMBRANE`); data/dataset was made with "cst"
    membrane: str | None = None
    #: elements across each half gap (``solve_sheet(gap_elements=...)``; None: the solver's
    #: default, :data:`parmslab.fem.mesh.DEFAULT_GAP_ELEMENTS`); data/dataset was made with 2
    gap_elements: int | None = None
    #: the continuation's load-stepping schedule (``solve_sheet(load_steps=...)``; None: the
    #: solver's default, :data:`parmslab.fem.solver.DEFAULT_LOAD_STEPS`); data/dataset was made
    #: with "v1"
    load_steps: str | None = None

    def __post_init__(self) -> None:
        if self.element not in ("triangle", "spline"):
            raise ValueError(f"element must be 'triangle' or 'spline', got {self.element!r}")
        from .fem.shell import check_membrane
        check_membrane(self.membrane)
        integer("gap_elements", self.gap_elements, 1, none=True)
        self._load_steps()

    def _gap_elements(self) -> int:
        from .fem.sheet import default_gap_elements
        return int(self.gap_elements) if self.gap_elements is not None else default_gap_elements(self.element)

    @property
    def n_chunks(self) -> int:
        return int(math.ceil(self.n_samples / self.chunk))

    def _load_steps(self) -> str:
        from .fem.solver import check_load_steps
        return check_load_steps(self.load_steps)

    def _membrane(self) -> str | None:
        from .fem.shell import check_membrane
        return None if self.element == "spline" else check_membrane(self.membrane)

    def to_json(self) -> dict:
        lam = Laminate()
        from .fem.mesh import default_element_size
        return {
            "n_samples": self.n_samples, "sampler": self.sampler, "seed": self.seed, "chunk": self.chunk,
            "grid": self.grid, "geometry": dataclasses.asdict(self.geometry), "beta": self.beta,
            "h": self.h if self.h is not None else default_element_size(self.geometry),
            "gap_elements": self._gap_elements(), "blockers": self.blockers,
            "load_steps": self._load_steps(),
            "element": self.element, "membrane": self._membrane(),
            "laminate": [dataclasses.asdict(L) for L in lam.layers],
            "load_path": "ramped from flat (Newton continuation), see parmslab.fem.solver",
            "test_split": f"sample i is test when i % {TEST_EVERY} == {TEST_EVERY - 1}",
            "units": {"V": "V", "disp": "mm", "stability": "N/mm", "energy": "N mm", "seconds": "s"},
            "synthetic": "FEM results of parmslab.fem (not measurements)",
        }


#: what a manifest written before a spec key existed meant by it
_BEFORE_KEY = {"element": "triangle", "membrane": "cst", "load_steps": "v1"}


def _before_key(k: str, spec_json: dict):
    """A key missing from an older spec: the value it had then (no membrane for a spline)."""
    if k == "membrane" and spec_json.get("element", "triangle") != "triangle":
        return None
    if k == "gap_elements":     # the solver's default before the key was recorded
        return 1 if spec_json.get("element", "triangle") == "spline" else 2
    return _BEFORE_KEY.get(k)


def _check_manifest(out: Path, spec: DatasetSpec) -> None:
    mf = out / "manifest.json"
    new = spec.to_json()
    if mf.exists():
        old = json.loads(mf.read_text())
        for k in ("sampler", "seed", "chunk", "grid", "geometry", "beta", "h", "gap_elements", "blockers",
                  "laminate", "element", "membrane", "load_steps"):
            was = old["spec"].get(k, _before_key(k, old["spec"]))
            if was != new.get(k):
                raise ValueError(f"{out} holds a dataset with {k}={was!r}; asked {k}={new.get(k)!r}")
        if new["n_samples"] > old["spec"]["n_samples"]:
            old["spec"]["n_samples"] = new["n_samples"]
        old.setdefault("runs", []).append(_run_info())
        mf.write_text(json.dumps(old, indent=1))
    else:
        out.mkdir(parents=True, exist_ok=True)
        mf.write_text(json.dumps({"spec": new, "runs": [_run_info()]}, indent=1))


def _run_info() -> dict:
    return {"started": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "parmslab": __version__, "git_commit": _git_commit(), "command": " ".join(sys.argv),
            "python": sys.version.split()[0], "numpy": np.__version__}


# ---------------------------------------------------------------- generation
def _chunk_path(out: Path, c: int) -> Path:
    return out / f"chunk_{c:05d}.h5"


def complete_chunks(out: str | Path) -> list[int]:
    """Indices of the finished chunk files in ``out``."""
    import h5py
    done = []
    for p in sorted(Path(out).glob("chunk_*.h5")):
        try:
            with h5py.File(p, "r") as f:
                if f.attrs.get("complete", False):
                    done.append(int(p.stem.split("_")[1]))
        except OSError:
            continue
    return done


def _quantise(J: Array) -> tuple[NDArray[np.int8], NDArray[np.float32]]:
    """(m, p, k) float -> int8 codes and a (m, k) scale: ``J ~ codes * scale[:, None, :]``."""
    amax = np.max(np.abs(J), axis=1)
    scale = np.where(np.isfinite(amax), np.maximum(amax, 1e-30) / 127.0, np.nan).astype(np.float32)
    q = np.where(np.isfinite(J), np.rint(J / np.where(np.isfinite(scale), scale, 1.0)[:, None, :]), 0)
    return np.clip(q, -127, 127).astype(np.int8), scale


def solve_chunk(spec_json: dict, c: int, out: str, progress=None) -> int:
    """Solve chunk ``c`` of a dataset and write it atomically; returns the number of samples."""
    import h5py

    from .fem import FEMConvergenceError, sheet_sensitivity, solve_sheet

    g = ArrayGeometry(**spec_json["geometry"])
    n, chunk = spec_json["n_samples"], spec_json["chunk"]
    start = c * chunk
    m = min(chunk, n - start)
    V = sample_voltages(m, spec_json["sampler"], spec_json["seed"], g, start=start)
    ng = spec_json["grid"]
    disp = np.full((m, ng, ng, 3), np.nan)
    conv = np.zeros(m, bool)
    stab = np.full(m, np.nan)
    energy = np.full(m, np.nan)
    iters = np.zeros(m, np.int32)
    secs = np.zeros(m)
    load = np.zeros(m)
    dzdV = np.full((m, ng * ng, g.rows * g.cols), np.nan, dtype=np.float32)
    branch = []
    ge = spec_json.get("gap_elements", _before_key("gap_elements", spec_json))
    for k in range(m):
        t0 = time.perf_counter()
        try:
            s = solve_sheet(V[k], geometry=g, beta=spec_json["beta"], h=spec_json["h"],
                            blockers=spec_json["blockers"], stability=True,
                            element=spec_json.get("element", "triangle"),
                            gap_elements=ge,
                            membrane=spec_json.get("membrane", _before_key("membrane", spec_json)),
                            load_steps=spec_json.get("load_steps", _before_key("load_steps", spec_json)))
            disp[k] = s.grid(ng)
            conv[k] = True
            stab[k] = s.stability
            energy[k] = s.energy
            iters[k] = s.iterations
            load[k] = 1.0
            branch.append(s.branch)
            try:   # exact dz/dV on the sample's branch (implicit function theorem): one factorisation
                dzdV[k] = sheet_sensitivity(s, n=ng, h=spec_json["h"], blockers=spec_json["blockers"],
                                            gap_elements=ge, component="z")
            except Exception:   # pragma: no cover - singular at a limit point: left NaN
                pass
        except FEMConvergenceError as e:
            load[k] = e.load_fraction
            branch.append("failed")
        secs[k] = time.perf_counter() - t0
        if progress is not None:
            progress(1)
    idx = np.arange(start, start + m)
    path = _chunk_path(Path(out), c)
    tmp = path.with_suffix(".h5.part")
    with h5py.File(tmp, "w") as f:
        f.create_dataset("index", data=idx)
        f.create_dataset("V", data=V)
        f.create_dataset("disp", data=disp, compression="gzip", shuffle=True)
        # int8 with a scale per sample and pixel (error <= 0.4 % of the column's largest entry)
        # keeps the shipped dataset small (~14 kB per sample); scale NaN where not available
        q, scale = _quantise(dzdV)
        f.create_dataset("dzdV", data=q, compression="gzip", shuffle=True)
        f.create_dataset("dzdV_scale", data=scale)
        f.create_dataset("converged", data=conv)
        f.create_dataset("stability", data=stab)
        f.create_dataset("energy", data=energy)
        f.create_dataset("iterations", data=iters)
        f.create_dataset("seconds", data=secs)
        f.create_dataset("load_fraction", data=load)
        f.create_dataset("branch", data=np.array(branch, dtype="S16"))
        f.create_dataset("test", data=(idx % TEST_EVERY) == TEST_EVERY - 1)
        f.attrs["spec"] = json.dumps(spec_json)
        f.attrs["run"] = json.dumps(_run_info())
        f.attrs["complete"] = True
    os.replace(tmp, path)
    return m


def generate(n_samples: int, sampler: str = "paper", seed: int = 0, workers: int = 1,
             out: str | Path = "data/dataset", chunk: int = 10, scheduler: str | None = None,
             geometry: ArrayGeometry = ArrayGeometry(), beta: float = DEFAULT_BETA, h: float | None = None,
             max_chunks: int | None = None, progress: bool = True, element: str = "triangle",
             membrane: str | None = None, gap_elements: int | None = None,
             load_steps: str | None = None) -> Path:
    """Generate (or resume) a dataset of FEM solutions.

    Parameters
    ----------
    n_samples : int
        Total samples (train and test), >= 1.
    sampler : {"paper", "uniform", "sobol"}
    seed : int
    workers : int
        Local processes (>= 1); ignored with ``scheduler``. With more than one, each is a
        spawned process whose FEM runs on one thread (:func:`parmslab.fem.linalg.set_threads`);
        with one, the FEM uses :func:`~parmslab.fem.linalg.threads` (the idle cores). On the
        2-core machine two single-threaded workers should give the higher throughput (from the
        per-iteration costs in ``docs/benchmarks.md``, default mesh: two iterations per 36 ms against one per
        22 ms on two threads; not measured as a whole run).
    out : path
        Dataset directory (created; resumed if it already holds this dataset).
    chunk : int
        Samples per chunk file (the unit of checkpointing), >= 1.
    scheduler : str, optional
        Address of a Dask scheduler (``tcp://host:8786``); needs ``dask.distributed``.
    geometry, beta (1/V), h (mm)
        Passed to :func:`parmslab.fem.solve_sheet`.
    max_chunks : int, optional
        Stop after this many new chunks (for bounded runs).
    element : {"triangle", "spline"}
        The FEM discretisation (:func:`parmslab.fem.solve_sheet`); recorded in the manifest, and a
        directory holding the other element's samples is refused.
    membrane : {"cst", "patch"}, optional
        The triangle shell's membrane strain (default the solver's,
        :data:`parmslab.fem.shell.DEFAULT_MEMBRANE`); recorded and checked the same way.
    gap_elements : int, optional
        Elements across each half gap (default the solver's,
        :data:`parmslab.fem.mesh.DEFAULT_GAP_ELEMENTS`; ``data/dataset``: 2); recorded and checked
        the same way.
    load_steps : {"v1", "v2", "v3"}, optional
        The continuation's load-stepping schedule (default the solver's,
        :data:`parmslab.fem.solver.DEFAULT_LOAD_STEPS`; ``data/dataset``: "v1"); recorded and
        checked the same way (on a sample that passes a limit point the load levels can decide
        the branch).

    Returns
    -------
    Path of the dataset directory.
    """
    integer("n_samples", n_samples, 1)
    if sampler not in SAMPLERS:
        raise ValueError(f"sampler must be one of {SAMPLERS}, got {sampler!r}")
    integer("workers", workers, 1)
    integer("chunk", chunk, 1)
    # every argument is checked before anything is written (a bad one must not leave a manifest)
    integer("seed", seed, 0)
    if not isinstance(geometry, ArrayGeometry):
        raise TypeError(f"geometry must be an ArrayGeometry, got {type(geometry).__name__} {geometry!r}")
    beta = real("beta", beta, "1/V", 0.0, 1.0)
    if h is not None:
        h = real("h", h, "mm", 0.0, lo_open=True)
    integer("max_chunks", max_chunks, 0, none=True)
    out = Path(out)
    spec = DatasetSpec(int(n_samples), sampler, int(seed), int(chunk), 20, geometry, float(beta), h,
                       element=element, membrane=membrane, gap_elements=gap_elements, load_steps=load_steps)
    _check_manifest(out, spec)
    sj = spec.to_json()
    done = set(complete_chunks(out))
    todo = [c for c in range(spec.n_chunks) if c not in done]
    if max_chunks is not None:
        todo = todo[:max_chunks]
    total = sum(min(chunk, n_samples - c * chunk) for c in todo)
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=total, desc="FEM samples", unit="sample")
    try:
        if scheduler:
            try:
                from dask.distributed import Client
            except ImportError:
                raise ImportError("a Dask scheduler was given but dask.distributed is not installed: "
                                  "pip install 'dask[distributed]'") from None
            client = Client(scheduler)
            futs = [client.submit(solve_chunk, sj, c, str(out), pure=False) for c in todo]
            from dask.distributed import as_completed as das_completed
            for f in das_completed(futs):
                m = f.result()
                if bar:
                    bar.update(m)
        elif workers == 1:
            for c in todo:
                solve_chunk(sj, c, str(out), progress=(bar.update if bar else None))
        else:
            # spawned (not forked: numba's thread pool is not fork-safe), one FEM thread each
            import multiprocessing
            with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                     initializer=_one_thread_worker) as ex:
                futs = {ex.submit(solve_chunk, sj, c, str(out)): c for c in todo}
                for f in as_completed(futs):
                    m = f.result()
                    if bar:
                        bar.update(m)
    finally:
        if bar:
            bar.close()
    return out


def _one_thread_worker() -> None:
    """Worker-process initialiser: the workers share the cores, so each FEM solve runs on one."""
    from .fem.linalg import set_threads
    set_threads(1)


# -------------------------------------------------------------------- loading
@dataclass
class Dataset:
    """A loaded FEM dataset (complete chunks only), sorted by sample index.

    Attributes
    ----------
    V : (n, rows, cols) voltages, V.
    disp : (n, g, g, 3) displacement on the sampling grid, mm (NaN where not converged).
    converged, stability (N/mm), energy (N mm), iterations, seconds, branch, index.
    test : (n,) bool, the test split.
    spec : the manifest's spec.

    Examples
    --------
    >>> import numpy as np
    >>> d = Dataset(V=np.zeros((2, 6, 6)), disp=np.zeros((2, 20, 20, 3)), converged=np.ones(2, bool),
    ...             stability=np.ones(2), energy=np.ones(2), iterations=np.ones(2, int),
    ...             seconds=np.ones(2), branch=np.array(["ramp"] * 2), index=np.arange(2),
    ...             test=np.array([False, True]), spec={})
    >>> d.z.shape, len(d.split("train")), len(d.split("test"))
    ((2, 20, 20), 1, 1)
    """

    V: Array
    disp: Array
    converged: NDArray[np.bool_]
    stability: Array
    energy: Array
    iterations: NDArray[np.int64]
    seconds: Array
    branch: NDArray
    index: NDArray[np.int64]
    test: NDArray[np.bool_]
    spec: dict
    dzdV: Array | None = None

    @property
    def has_jacobian(self) -> NDArray[np.bool_]:
        """Which samples carry their exact ``dzdV`` (chunks written since the Jacobians were stored)."""
        if self.dzdV is None:
            return np.zeros(len(self), bool)
        return np.isfinite(self.dzdV).all(axis=(1, 2))

    def __len__(self) -> int:
        return int(len(self.index))

    @property
    def z(self) -> Array:
        """(n, g, g) z displacement, mm."""
        return self.disp[..., 2]

    def split(self, which: str = "train", converged_only: bool = True) -> "Dataset":
        """The train or test subset (only converged samples by default)."""
        if which not in ("train", "test"):
            raise ValueError(f"which must be 'train' or 'test', got {which!r}")
        m = self.test if which == "test" else ~self.test
        if converged_only:
            m = m & self.converged
        return self.subset(m)

    def subset(self, mask) -> "Dataset":
        f = {k.name: getattr(self, k.name) for k in dataclasses.fields(self)}
        return Dataset(**{k: (v[mask] if isinstance(v, np.ndarray) else v) for k, v in f.items()})


def load(path: str | Path = "data/dataset", jacobians: bool = False) -> Dataset:
    """Load the complete chunks of a dataset directory (or a single chunk file).

    ``jacobians=True`` also loads ``dzdV`` (n, grid**2, rows*cols) float32, mm/V: the exact
    sensitivity of each sample's z on its branch (:func:`parmslab.fem.sheet_sensitivity`),
    stored as int8 with a scale per sample and pixel (error <= 0.4 % of that column's largest
    entry), NaN for the samples of chunks written before it was stored (see
    :attr:`Dataset.has_jacobian`).
    """
    import h5py
    p = Path(path)
    files = [p] if p.is_file() else sorted(p.glob("chunk_*.h5"))
    keys = ("index", "V", "disp", "converged", "stability", "energy", "iterations", "seconds", "branch", "test")
    parts: dict[str, list] = {k: [] for k in keys}
    jac: list = []
    spec: dict = {}
    for fpath in files:
        with h5py.File(fpath, "r") as f:
            if not f.attrs.get("complete", False):
                continue
            for k in keys:
                parts[k].append(f[k][...])
            spec = json.loads(f.attrs["spec"])
            if jacobians:
                m, ng = f["disp"].shape[0], f["disp"].shape[1]
                jac.append(f["dzdV"][...].astype(np.float32) * f["dzdV_scale"][...][:, None, :] if "dzdV" in f
                           else np.full((m, ng * ng, f["V"].shape[1] * f["V"].shape[2]), np.nan, np.float32))
    if not parts["index"]:
        raise ValueError(f"no complete dataset chunks in {path}")
    arr = {k: np.concatenate(v) for k, v in parts.items()}
    order = np.argsort(arr["index"])
    arr = {k: v[order] for k, v in arr.items()}
    arr["branch"] = arr["branch"].astype(str)
    dz = np.concatenate(jac)[order] if jacobians else None
    return Dataset(spec=spec, dzdV=dz, **arr)


# ------------------------------------------------------------------------ CLI
@cli("python -m parmslab.dataset")
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m parmslab.dataset", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("generate", help="generate or resume a dataset")
    g.add_argument("--n", type=int, required=True, help="total samples (train + test)")
    g.add_argument("--sampler", default="paper", choices=SAMPLERS)
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--workers", type=int, default=1)
    g.add_argument("--chunk", type=int, default=10)
    g.add_argument("--out", default="data/dataset")
    g.add_argument("--scheduler", default=None, help="Dask scheduler address (optional)")
    g.add_argument("--max-chunks", type=int, default=None)
    g.add_argument("--element", default="triangle", choices=("triangle", "spline"),
                   help="FEM discretisation (default: the triangle shell of data/dataset)")
    g.add_argument("--membrane", default=None, choices=("cst", "patch"),
                   help="the triangle shell's membrane strain (default: the solver's; data/dataset: cst)")
    g.add_argument("--gap-elements", type=arg_int(1), default=None,
                   help="elements across each half gap (default: the solver's, 1; data/dataset: 2)")
    from .fem.solver import LOAD_STEPS
    g.add_argument("--load-steps", default=None, choices=tuple(LOAD_STEPS),
                   help="the continuation's load-stepping schedule (default: the solver's, v3; data/dataset: v1)")
    i = sub.add_parser("info", help="summarise a dataset")
    i.add_argument("path", nargs="?", default="data/dataset")
    a = ap.parse_args(argv)
    if a.cmd == "generate":
        generate(a.n, a.sampler, a.seed, a.workers, a.out, a.chunk, a.scheduler, max_chunks=a.max_chunks,
                 element=a.element, membrane=a.membrane, gap_elements=a.gap_elements,
                 load_steps=a.load_steps)
        return 0
    d = load(a.path)
    rng = np.nanmax(d.z.reshape(len(d), -1), 1) - np.nanmin(d.z.reshape(len(d), -1), 1)
    print(f"{len(d)} samples ({int((~d.test).sum())} train, {int(d.test.sum())} test), "
          f"{int(d.converged.sum())} converged, {int(np.sum(d.stability > 0))} stable; "
          f"height range {np.nanmin(rng):.1f}-{np.nanmax(rng):.1f} mm (median {np.nanmedian(rng):.1f}); "
          f"{np.mean(d.seconds):.1f} s per sample")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
