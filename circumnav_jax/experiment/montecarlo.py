"""Monte-Carlo engine: M independent trials with vmap, chunked, sharded over devices.

Trial t of a run always uses ``jax.random.fold_in(key, t)``, so its numbers do not
depend on the chunk size, the number of devices or the order chunks run in. Methods that
are compared run inside the same trial function on the same simulated measurements
(common random numbers), so they can be compared with paired statistics.

Chunks bound memory: one compiled function of fixed chunk size serves every chunk (the
last chunk is padded with extra trial indices whose results are dropped). When several
devices are visible (several accelerators, or CPU cores exposed as host devices by the
CLI), each chunk is split over them with ``shard_map``.
"""

from __future__ import annotations

import sys
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["trial_keys", "run_trials", "compile_trials", "CompiledTrials", "default_chunk_size", "show_progress",
           "in_jupyter_kernel", "progress_bar", "step_bar"]


# ---- progress (shared by the Monte-Carlo runs, the sweeps and SITL) --------------------------

def in_jupyter_kernel() -> bool:
    """True inside a running IPython/Jupyter kernel (ipykernel loaded and its shell active)."""
    if "ipykernel" not in sys.modules or "IPython" not in sys.modules:
        return False
    try:
        shell = sys.modules["IPython"].get_ipython()
    except Exception:  # noqa: BLE001 - an odd IPython: no kernel
        return False
    return shell is not None and getattr(shell, "kernel", None) is not None


def show_progress(progress: bool | None) -> bool:
    """Whether to show a progress bar: ``progress`` when given; for None, when stderr is a
    terminal or the code runs inside a Jupyter kernel."""
    if progress is not None:
        return bool(progress)
    isatty = getattr(sys.stderr, "isatty", None)
    try:
        tty = bool(isatty()) if isatty is not None else False
    except ValueError:  # a closed stream
        tty = False
    return tty or in_jupyter_kernel()


def progress_bar(total: int, desc: str, unit: str, compiling: bool = True):
    """A ``tqdm.auto`` bar on stderr (a widget in Jupyter when ipywidgets is installed, text
    otherwise); with ``compiling`` it shows the status "compiling" until :func:`step_bar`
    first advances it (the first chunk or block compiles the function)."""
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, postfix="compiling" if compiling else None)


def step_bar(bar, n: int = 1) -> None:
    """Advance ``bar`` (None: nothing) by n, clearing the "compiling" status at the first step."""
    if bar is None:
        return
    if bar.n == 0 and bar.postfix:
        bar.set_postfix_str("", refresh=False)
    bar.update(n)


class CompiledTrials(NamedTuple):
    """A compiled chunk function and the chunk size it was compiled for."""

    fn: Callable
    chunk: int


def trial_keys(key, start: int, n: int):
    """Keys of trials start .. start + n - 1: fold_in(key, t)."""
    idx = jnp.arange(start, start + n, dtype=jnp.uint32)
    return jax.vmap(jax.random.fold_in, in_axes=(None, 0))(key, idx)


def default_chunk_size(n_trials: int, n_devices: int | None = None, cap: int = 2048) -> int:
    n_devices = n_devices or jax.device_count()
    c = min(n_trials, cap)
    return int(-(-c // n_devices) * n_devices)


def compile_trials(trial_fn: Callable, n_args: int, chunk: int, devices=None, batched: bool = False) -> CompiledTrials:
    """jit(vmap(trial_fn)) over a chunk of keys, split over ``devices`` when there are several.

    batched: ``trial_fn`` takes the chunk of keys (C,) itself and returns outputs with a
    leading axis C (e.g. the closed loop, which runs faster with the trials as its last axis).

    Pass the result to :func:`run_trials` as ``compiled=`` to reuse one compilation across
    runs that differ only in their array arguments (e.g. the study's noise hypotheses).
    """
    devices = list(devices) if devices is not None else jax.devices()
    batched = trial_fn if batched else jax.vmap(trial_fn, in_axes=(0,) + (None,) * n_args)
    if len(devices) > 1 and chunk % len(devices) == 0:
        from jax.sharding import Mesh, PartitionSpec as P

        mesh = Mesh(np.array(devices), ("trials",))
        batched = jax.shard_map(
            batched, mesh=mesh, in_specs=(P("trials"),) + (P(),) * n_args, out_specs=P("trials"),
            check_vma=False,
        )
    return CompiledTrials(jax.jit(batched), chunk)


def run_trials(
    trial_fn: Callable,
    key,
    n_trials: int,
    *args: Any,
    chunk_size: int | None = None,
    devices=None,
    progress: bool | None = None,
    desc: str = "trials",
    compiled: CompiledTrials | None = None,
):
    """Run ``trial_fn(key_t, *args)`` for t = 0 .. n_trials - 1 and stack the results.

    Args:
      trial_fn: unbatched function of a PRNG key and array arguments, returning a pytree.
      key: the run's key.
      n_trials: M.
      *args: pytrees shared by all trials (e.g. Params); they are traced, not baked in,
        so changing their values does not recompile.
      chunk_size: trials per compiled call (default: up to 2048, a multiple of the device count).
      devices: devices to shard each chunk over (default: all visible devices).
      progress: show a progress bar over chunks (``tqdm.auto``: a terminal or Jupyter; also for
        a single chunk, with the status "compiling" until the first chunk returns); None (the
        default): when stderr is a terminal or inside a Jupyter kernel (:func:`show_progress`).
      compiled: the result of :func:`compile_trials` for this trial_fn (its chunk size wins).
    Returns:
      The pytree of trial_fn's outputs as numpy arrays with a leading axis of size n_trials.
    """
    if n_trials < 1:
        raise ValueError(f"n_trials must be >= 1, got {n_trials}")
    if compiled is not None:
        fn, chunk = compiled.fn, compiled.chunk
    else:
        devices = list(devices) if devices is not None else jax.devices()
        chunk = int(chunk_size or default_chunk_size(n_trials, len(devices)))
        if chunk < 1:
            raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
        fn = compile_trials(trial_fn, len(args), chunk, devices).fn
    starts = list(range(0, n_trials, chunk))
    bar = progress_bar(len(starts), desc, "chunk") if show_progress(progress) else None
    outs = []
    try:
        for s in starts:
            keys = trial_keys(key, s, chunk)
            res = jax.device_get(fn(keys, *args))
            n_keep = min(chunk, n_trials - s)
            outs.append(jax.tree_util.tree_map(lambda a: np.asarray(a)[:n_keep], res))
            step_bar(bar)
    finally:
        if bar is not None:
            bar.close()
    return jax.tree_util.tree_map(lambda *a: np.concatenate(a, axis=0), *outs)
