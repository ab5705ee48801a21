"""Loading the exported step functions (``circumnav export``) on the companion computer.

:func:`load_artifacts` reads ``manifest.json`` (format ``circumnav-export/2``), checks the
sha256 of every blob against it (a mismatch is refused: :class:`ArtifactError` naming the
file, the expected and the actual hash), checks the x64 flag (the functions are float64:
x64 is enabled here, at the runtime's entry, and a process where jax already runs without
x64 is refused), deserialises each function with :func:`jax.export.deserialize`, compiles it
ahead of time for its packed input shapes and warms it up. :class:`Artifacts` is ready to
fly only after :meth:`Artifacts.warm_up` has run every function (the runtime will not arm
before).

Calling convention (see ``circumnav_jax.agent.export``): every function takes three packed
vectors (float64, int32, bool) and returns three; the manifest lists each named leaf's
[name, dtype, offset, shape]. :class:`PackedFunction` packs a dict of numpy arrays, calls
the compiled function and unpacks its outputs into a dict of numpy arrays (copies).

Never imports ``circumnav_jax``.
"""

from __future__ import annotations

import hashlib
import json
import os
import time

import numpy as np

__all__ = ["FORMAT", "ArtifactError", "PackedFunction", "Artifacts", "load_artifacts", "file_sha256"]

FORMAT = "circumnav-export/2"
DTYPES = ("float64", "int32", "bool")
FUNCTIONS = ("init", "predict", "update")  # required; "detect" (pixel detections to q_i0) when exported


class ArtifactError(RuntimeError):
    """The artifacts are missing, altered or incompatible with this runtime."""


def file_sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


class _Views:
    """Named views into packed vectors, made on access (a mapping)."""

    __slots__ = ("bufs", "index")

    def __init__(self, bufs, index):
        self.bufs, self.index = bufs, index

    def __getitem__(self, name):
        k, a, b, shape = self.index[name]
        return self.bufs[k][a:b].reshape(shape)

    def __contains__(self, name):
        return name in self.index

    def keys(self):
        return self.index.keys()

    def items(self):
        return ((n, self[n]) for n in self.index)


class PackedFunction:
    """One compiled exported function on named numpy leaves.

    Slow path (tests, replay): ``f(dict) -> dict``. Fast path (the real-time loop): write
    into the preallocated input buffers through ``f.inp[name]`` (numpy views), call
    ``f.run()`` and read ``f.out[name]`` (views into the returned vectors, valid until the
    next run; copy what must be kept).
    """

    def __init__(self, name: str, compiled, inputs: dict, outputs: dict):
        self.name = name
        self._compiled = compiled
        self.inputs, self.outputs = inputs, outputs
        self.input_names = [f[0] for f in inputs["fields"]]
        self.output_names = [f[0] for f in outputs["fields"]]
        self.in_bufs = [np.zeros(inputs["sizes"][t], dtype=t) for t in DTYPES]
        v = self._views(self.in_bufs, inputs)
        self.inp = {n: v[n] for n in self.input_names}  # persistent buffers: views made once
        self.out_bufs = None
        self._out_index = self._index(outputs)
        self.out = _Views([np.zeros(outputs["sizes"][t], dtype=t) for t in DTYPES], self._out_index)

    @staticmethod
    def _index(pk):
        """name -> (dtype position, start, stop, shape): precomputed slices."""
        pos = {t: k for k, t in enumerate(DTYPES)}
        return {name: (pos[dtype], off, off + int(np.prod(shape, dtype=np.int64)), tuple(shape))
                for name, dtype, off, shape in pk["fields"]}

    @classmethod
    def _views(cls, bufs, pk):
        return _Views(bufs, cls._index(pk))

    def set_inputs(self, d: dict, *, require_all: bool = True) -> None:
        for name, dtype, off, shape in self.inputs["fields"]:
            if name not in d:
                if require_all:
                    raise KeyError(f"{self.name}: input {name!r} missing")
                continue
            a = np.asarray(d[name], dtype=dtype)
            if a.size != self.inp[name].size:
                raise ValueError(f"{self.name}: input {name!r} has {a.size} values, expected shape {tuple(shape)}")
            self.inp[name][...] = a.reshape(shape)

    def run(self) -> dict:
        res = self._compiled(*self.in_bufs)
        self.out_bufs = [np.asarray(v) for v in res]
        self.out = _Views(self.out_bufs, self._out_index)
        return self.out

    def __call__(self, d: dict) -> dict:
        self.set_inputs(d)
        out = self.run()
        return {n: (v.copy() if v.shape else v[()].copy()) for n, v in out.items()}


class Artifacts:
    """The loaded, checked and compiled functions with their manifest."""

    def __init__(self, directory: str, manifest: dict, functions: dict, manifest_sha256: str):
        self.directory = directory
        self.manifest = manifest
        self.functions = functions
        self.manifest_sha256 = manifest_sha256
        self.warm = False
        self.warmup_latency_ms: dict = {}

    def __getattr__(self, name):
        fns = self.__dict__.get("functions", {})
        if name in fns:
            return fns[name]
        raise AttributeError(name)

    @property
    def n_agents(self) -> int:
        return int(self.manifest["n_agents"])

    @property
    def dt(self) -> float:
        return float(self.manifest["dt"])

    @property
    def uwb_samples(self) -> int:
        return int(self.manifest["uwb_samples"])

    @property
    def message_fields(self) -> list:
        return [(n, tuple(s), t) for n, s, t in self.manifest["message"]]

    def zeros(self, fn: str) -> dict:
        """Zero inputs of a function (finite positive-definite covariances are the caller's job)."""
        f = self.functions[fn]
        return {n: np.zeros(s, dtype=t) for n, t, _, s in f.inputs["fields"]}

    def warm_up(self, n: int = 20) -> dict:
        """Run every function ``n`` times on zero inputs (first calls allocate); records
        median latencies (ms). Must run before arming."""
        for name, f in self.functions.items():
            d = self.zeros(name)
            ts = []
            for _ in range(n):
                t = time.perf_counter()
                f(d)
                ts.append(time.perf_counter() - t)
            self.warmup_latency_ms[name] = float(np.median(ts) * 1e3)
        self.warm = True
        return self.warmup_latency_ms


def _enable_x64():
    import jax

    if not jax.config.jax_enable_x64:
        jax.config.update("jax_enable_x64", True)
    # run each call in the calling thread (the loop's, at its real-time priority) instead of
    # handing it to a worker thread: about 0.1 ms less per call here, and no second wake-up
    jax.config.update("jax_cpu_enable_async_dispatch", False)
    import jax.numpy as jnp

    if jnp.zeros(()).dtype != np.float64:
        raise ArtifactError("the artifacts are float64 but jax here does not run with x64 enabled")
    return jax


def _initialise_lapack() -> None:
    """Have jax set up its CPU LAPACK kernels before a deserialised function calls one.

    jax (0.6 and 0.7 at least) sets them up lazily, when it first lowers a linear-algebra op; a
    deserialised function only calls them (``lapack_dgetrf_ffi``, ...), so in a fresh process
    that never lowered one, the call crashed the process (segmentation fault, measured with jax
    0.6.1 and 0.7.0). Lowering one tiny solve sets them up; it costs one small compilation.
    """
    import jax
    import jax.numpy as jnp

    jax.jit(jnp.linalg.solve).lower(jnp.eye(2), jnp.ones(2)).compile()


def load_artifacts(directory: str, *, expected_agents: int | None = None, warm_up: int = 20) -> Artifacts:
    """Load, check, compile ahead of time and (``warm_up`` > 0) warm up the exported functions."""
    mpath = os.path.join(directory, "manifest.json")
    try:
        with open(mpath, "rb") as fh:
            raw = fh.read()
    except FileNotFoundError:
        raise ArtifactError(f"no manifest.json in {directory!r}: run circumnav export first") from None
    try:
        manifest = json.loads(raw)
    except json.JSONDecodeError as e:
        raise ArtifactError(f"{mpath}: not valid JSON ({e})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise ArtifactError(f"{mpath}: format {manifest.get('format') if isinstance(manifest, dict) else None!r}, "
                            f"this runtime reads {FORMAT!r}")
    if manifest.get("x64") is not True:
        raise ArtifactError(f"{mpath}: x64 flag is {manifest.get('x64')!r}; this runtime flies float64 functions only")
    if "cpu" not in manifest.get("platforms", []):
        raise ArtifactError(f"{mpath}: exported for {manifest.get('platforms')}, not cpu")
    if expected_agents is not None and int(manifest.get("n_agents", -1)) != expected_agents:
        raise ArtifactError(f"{mpath}: exported for {manifest.get('n_agents')} agents, the config says {expected_agents}")
    missing = [f for f in FUNCTIONS if f not in manifest.get("functions", {})]
    if missing:
        raise ArtifactError(f"{mpath}: functions {missing} missing")
    names = list(FUNCTIONS) + [f for f in manifest["functions"] if f not in FUNCTIONS]
    blobs = {}
    for name in names:
        spec = manifest["functions"][name]
        path = os.path.join(directory, spec["file"])
        try:
            with open(path, "rb") as fh:
                blob = fh.read()
        except FileNotFoundError:
            raise ArtifactError(f"artifact {path!r} listed in the manifest is missing") from None
        actual = hashlib.sha256(blob).hexdigest()
        if actual != spec["sha256"]:
            raise ArtifactError(f"artifact {path!r}: sha256 {actual} does not match the manifest's {spec['sha256']}; "
                                f"refusing to load altered functions")
        blobs[name] = blob
    jax = _enable_x64()
    from jax import export as jexport

    if any(b"lapack_" in blob for blob in blobs.values()):
        _initialise_lapack()

    functions = {}
    for name in names:
        spec = manifest["functions"][name]
        try:
            exp = jexport.deserialize(bytearray(blobs[name]))
        except Exception as e:  # a blob of a different jax serialisation version
            raise ArtifactError(f"artifact {spec['file']}: cannot deserialise with jax {jax.__version__} "
                                f"(exported with {manifest.get('jax_version')}): {e}") from None
        shapes = [jax.ShapeDtypeStruct((spec["inputs"]["sizes"][t],), t) for t in DTYPES]
        compiled = jax.jit(exp.call).lower(*shapes).compile()  # ahead of time: no tracing in flight
        functions[name] = PackedFunction(name, compiled, spec["inputs"], spec["outputs"])
    art = Artifacts(directory, manifest, functions, hashlib.sha256(raw).hexdigest())
    if warm_up:
        art.warm_up(warm_up)
    return art
