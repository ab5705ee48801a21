"""``circumnav export``: serialise one agent's step functions with :mod:`jax.export` for the onboard runtime.

What is written to ``DIR``:

* ``init.jaxexport``, ``predict.jaxexport``, ``update.jaxexport``, ``detect.jaxexport``: the functions of
  :mod:`circumnav_jax.agent.functions` (the closed loop's own ``agent_predict``/``agent_update``
  and Algorithm 1), float64, platform ``cpu``, with every parameter (tuned gains included)
  folded in as constants;
* ``manifest.json``: format ``circumnav-export/2``; n_agents, dt, the raw-UWB buffer size,
  the x64 flag, jax and package versions, git commit, the parameters and their sha256
  (``param_hash``), the tuned file's sha256 when one was applied, and for every function its
  file, sha256 and calling convention.

Calling convention (why packed): a call with ~130 separate leaves costs about 1 ms of
dispatch on this CPU, more than the computation; so each function takes three packed
vectors ``(f64, i32, b)`` (float64, int32, bool) and returns three. The manifest lists,
per function and direction, every named leaf as ``[name, dtype, offset, shape]`` into the
vector of its dtype (C order), so the runtime packs and unpacks with numpy views and never
needs this package. The names are those of :func:`~circumnav_jax.agent.packing.layout`: the state is the
same prefix (``state_sizes``) of every function's vectors, and the message a packed record
(``message_packing``), so a step moves a handful of slices.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import os

import jax
import numpy as np
from jax import export as jax_export  # the submodule (not loaded by `import jax` before jax 0.7)

from circumnav_jax import __version__
from circumnav_jax.agent.functions import agent_functions
from circumnav_jax.agent.packing import DTYPES, pack, packing, unpack
from circumnav_jax.agent.tuned_file import apply_tuned
from circumnav_jax.estimation import event_triggered_dkf, relative_kf, stereo
from circumnav_jax.numerics.provenance import git_commit

__all__ = ["FORMAT", "REL_FILTERS", "TARGET_FILTERS", "param_table", "export_agent"]

FORMAT = "circumnav-export/2"
REL_FILTERS = {"modified_kf": relative_kf.modified_kf, "classical_kf": relative_kf.classical_kf,
               "bias_compensated_kf": relative_kf.bias_compensated_kf}
TARGET_FILTERS = {"ci_dkf": event_triggered_dkf.ci_dkf, "event_dkf": event_triggered_dkf.event_triggered_dkf,
                  "always_fuse_dkf": event_triggered_dkf.always_fuse_dkf, "local_kf": event_triggered_dkf.local_kf}


def param_table(params, cl) -> dict:
    """Every parameter leaf by its path (e.g. ``cl.control.kp``) as a nested list of floats."""
    out = {}
    for prefix, tree in (("params", params), ("cl", cl)):
        for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
            name = prefix + "".join(f".{p.name}" if hasattr(p, "name") else f".{p.idx}" if hasattr(p, "idx")
                                    else f".{p}" for p in path)
            out[name] = np.asarray(leaf, np.float64).tolist()
    return out


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def export_agent(out_dir: str, n_agents: int, params, cl, *,
                 dt: float = 0.1, uwb_rate_hz: float = 200.0, uwb_samples: int | None = None,
                 uwb_reset_after: int = 20, tuned: dict | None = None, tuned_path: str | None = None,
                 rel_filter: str = "modified_kf", target_filter: str = "ci_dkf") -> dict:
    """Export the per-agent functions of an ``n_agents`` swarm to ``out_dir``; returns the manifest.

    Needs x64 (the functions are float64): call after ``jax.config.update("jax_enable_x64", True)``.
    ``params`` and ``cl``: what flies, as :class:`circumnav_jax.sim.scenario.Params` and
    :class:`circumnav_jax.sim.closed_loop.ClosedLoopParams` (their defaults: ``default_params()``,
    ``default_closed_loop_params(n_agents, dt)``; every leaf is written to the manifest; the
    fields read are those of :func:`~circumnav_jax.agent.functions.agent_functions`).
    ``tuned`` (from :func:`~circumnav_jax.agent.tuned_file.load_tuned`) is applied to them first.
    ``uwb_samples``: rows of the raw-range buffer per period (default 2 x rate x dt, so a
    period may carry up to twice the nominal sample count; extra samples are dropped and
    counted by the runtime).
    ``rel_filter`` (one of :data:`REL_FILTERS`) and ``target_filter`` (:data:`TARGET_FILTERS`):
    the variants flown (the closed loop's defaults); other variants share the state layout, so
    a flight log can be replayed through them for comparison (``circumnav replay --variant``).
    """
    if not jax.config.jax_enable_x64:
        raise RuntimeError("circumnav export writes float64 functions: enable x64 first "
                           "(jax.config.update('jax_enable_x64', True)); the CLI does this")
    if n_agents < 2:
        raise ValueError(f"--agents must be at least 2 (got {n_agents})")
    if tuned is not None:
        params, cl = apply_tuned(tuned, params, cl)
    nominal = int(round(uwb_rate_hz * dt))
    uwb_samples = uwb_samples or 2 * nominal
    if rel_filter not in REL_FILTERS:
        raise ValueError(f"unknown relative filter {rel_filter!r}; choose from {sorted(REL_FILTERS)}")
    if target_filter not in TARGET_FILTERS:
        raise ValueError(f"unknown target filter {target_filter!r}; choose from {sorted(TARGET_FILTERS)}")
    fns = agent_functions(n_agents, params, cl, dt=dt, uwb_samples=uwb_samples,
                                     uwb_reset_after=uwb_reset_after, rel_filter=REL_FILTERS[rel_filter](dt),
                                     dkf_filter=TARGET_FILTERS[target_filter](dt))
    lay = fns.layout
    st = [("state." + n, s, t) for n, s, t in lay.state]
    sigs = {"init": (fns.init, lay.init_in, st), "predict": (fns.predict, lay.predict_in, lay.predict_out),
            "update": (fns.update, lay.update_in, lay.update_out), "detect": (fns.detect, lay.detect_in, lay.detect_out)}
    os.makedirs(out_dir, exist_ok=True)
    functions = {}
    for name, (fn, ins, outs) in sigs.items():
        pin, pout = packing(ins), packing(outs)

        def packed(f, i, b, fn=fn, pin=pin, pout=pout):
            return pack(fn(unpack((f, i, b), pin)), pout)

        specs = [jax.ShapeDtypeStruct((pin["sizes"][t],), t) for t in DTYPES]
        exp = jax_export.export(jax.jit(packed), platforms=["cpu"])(*specs)
        blob = bytes(exp.serialize())
        fname = f"{name}.jaxexport"
        tmp = os.path.join(out_dir, fname + ".tmp")
        with open(tmp, "wb") as fh:
            fh.write(blob)
        os.replace(tmp, os.path.join(out_dir, fname))
        functions[name] = {"file": fname, "sha256": _sha256(blob), "inputs": pin, "outputs": pout}
    table = param_table(params, cl)
    p_text = json.dumps(table, sort_keys=True, separators=(",", ":"))
    manifest = {
        "format": FORMAT,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "n_agents": n_agents, "dt": dt, "uwb_rate_hz": uwb_rate_hz, "uwb_samples": uwb_samples,
        "uwb_reset_after": uwb_reset_after, "neighbour_timeout_s": float(np.asarray(cl.comm.timeout_s)),
        "rel_filter": rel_filter, "target_filter": target_filter,
        "x64": True, "platforms": ["cpu"], "jax_version": jax.__version__,
        "circumnav_jax_version": __version__, "git_commit": git_commit(),
        "param_hash": _sha256(p_text.encode()), "params": table,
        "tuned": None if tuned is None else {"path": tuned_path, "values": tuned.get("values"),
                                              "sha256": _sha256(json.dumps(tuned, sort_keys=True).encode())},
        "state": [[n, list(s), t] for n, s, t in lay.state],
        "state_sizes": packing(st)["sizes"],
        "message": [[n, list(s), t] for n, s, t in lay.message],
        "message_packing": packing(lay.message),
        "camera": {k: np.asarray(v).tolist() for k, v in stereo.default_camera()._asdict().items()},
        "functions": functions,
    }
    tmp = os.path.join(out_dir, "manifest.json.tmp")
    with open(tmp, "w") as fh:
        json.dump(manifest, fh, indent=1)
    os.replace(tmp, os.path.join(out_dir, "manifest.json"))
    return manifest
