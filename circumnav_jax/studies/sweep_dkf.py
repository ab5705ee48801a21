"""Sweep study ``sweep-dkf``: target RMSE while occluded vs the DKF's epsilon and the occlusion fraction.

A grid over ``epsilon`` (the DKF's consensus gain, 0 < epsilon < 1; the paper gives no value,
the dkf-occlusion study uses 0.5) and ``occlusion_fraction`` (the share of the circle, seen
from the target, that the box hides; the study's box hides 0.229, about 6.9 s of each 30 s
revolution; see :mod:`circumnav_jax.studies.dkf_occlusion.sweep` for the geometry) x M trials of the dkf-occlusion
study's *walking* variant (the harder one: the target turns while hidden), run by
:func:`circumnav_jax.experiment.sweep.run_sweep` into a resumable Zarr store. For every method it writes
heatmaps of the occluded RMSE, line plots against the occlusion fraction with 95 % CI bands
(every method at epsilon = 0.5, and the paper's event-triggered DKF at every epsilon), a Markdown table and a JSON summary. Only the paper's DKFs use epsilon (the
covariance-intersection variant replaces the epsilon-weighted consensus by CI; the local KF
and the oracle have no consensus), so the other methods are flat in epsilon by construction:
the report lists the methods found exactly flat (a check of the sweep, not a result).
"""

from __future__ import annotations

import os
import time

import numpy as np

from circumnav_jax.experiment import sweep
from circumnav_jax.studies.output import figure, save_all, write_results
from circumnav_jax.studies.registry import SWEEP_STUDIES

__all__ = ["run", "figures", "EPSILON", "FRACTION", "LABELS"]

EPSILON = np.array([0.1, 0.3, 0.5, 0.7, 0.9])
FRACTION = np.array([0.1, 0.15, 0.2, 0.25, 0.3])
LABELS = {"event_dkf": "event-triggered DKF (paper)", "always_fuse_dkf": "always-fuse DKF",
          "ci_dkf": "event-triggered DKF + CI", "local_kf": "local KF", "centralized_kf": "centralized oracle KF"}


def _rmse_ci(mse):
    """(..., trial) per-trial MSE -> RMSE, lo, hi over the trials that have a value."""
    m = np.moveaxis(np.asarray(mse, float), -1, 0)
    ok = np.isfinite(m)
    n = ok.sum(0)
    mean = np.where(n > 0, np.nansum(m, 0) / np.maximum(n, 1), np.nan)
    var = np.where(n > 1, np.nansum((m - mean) ** 2, 0) / np.maximum(n - 1, 1), np.nan)
    from scipy import stats

    h = stats.t.ppf(0.975, np.maximum(n - 1, 1)) * np.sqrt(var / np.maximum(n, 1))
    return np.sqrt(mean), np.sqrt(np.maximum(mean - h, 0.0)), np.sqrt(mean + h)


def run(out_dir: str, eps_values=None, frac_values=None, trials: int = 100, seed: int = 0, scenario=None,
        params=None, progress: bool | None = None, trial_chunk: int = 50, scheduler=None) -> dict:
    """Run (or resume) the sweep into ``out_dir/sweep.zarr`` and write figures, report and JSON."""
    t0 = time.perf_counter()
    eps = EPSILON if eps_values is None else np.asarray(eps_values, float)
    frac = FRACTION if frac_values is None else np.asarray(frac_values, float)
    os.makedirs(out_dir, exist_ok=True)
    spec = sweep.SweepSpec("dkf-occlusion", {"epsilon": eps, "occlusion_fraction": frac}, trials, seed,
                           grid_rows=1, trial_chunk=trial_chunk)
    store = os.path.join(out_dir, "sweep.zarr")
    r = sweep.run_sweep(spec, store, study=SWEEP_STUDIES[spec.study], scenario=scenario, params=params,
                        progress=progress, scheduler=scheduler)
    ds = sweep.open_sweep(store)
    methods, occ, rmse, lo, hi, share = _stats(ds)
    vis = np.moveaxis(ds["mse_visible"].transpose("epsilon", "occlusion_fraction", "trial", "method").values, 2, -1)
    rmse_vis = np.sqrt(np.nanmean(vis, -1))
    anees = np.nanmean(np.moveaxis(ds["anees"].transpose("epsilon", "occlusion_fraction", "trial", "method").values,
                                   2, -1), -1)
    ie = int(np.argmin(np.abs(eps - 0.5)))
    files = save_all(figures(ds), out_dir)
    flat = [m for i, m in enumerate(methods) if np.array_equal(occ[..., i, :], np.broadcast_to(
        occ[:1, :, i, :], occ[..., i, :].shape), equal_nan=True)]
    best_eps = {m: {f"{f:g}": float(eps[int(np.nanargmin(rmse[:, j, i]))]) for j, f in enumerate(frac)}
                for i, m in enumerate(methods) if m not in flat}
    summary = {
        "study": "sweep-dkf", "trials": trials, "seed": seed, "variant": "walking",
        "epsilon": eps.tolist(), "occlusion_fraction": frac.tolist(),
        "measured_occluded_share": share[ie].tolist(),
        "rmse_occluded": {m: rmse[..., i].tolist() for i, m in enumerate(methods)},
        "rmse_occluded_ci": {m: np.stack([lo[..., i], hi[..., i]], -1).tolist() for i, m in enumerate(methods)},
        "rmse_visible": {m: rmse_vis[..., i].tolist() for i, m in enumerate(methods)},
        "anees": {m: anees[..., i].tolist() for i, m in enumerate(methods)},
        "best_epsilon_by_fraction": best_eps, "flat_in_epsilon": flat,
        "store": store, "sweep": r, "figures": files, "seconds": time.perf_counter() - t0,
    }
    _report(out_dir, summary, eps, frac, methods, rmse, lo, hi, share[ie], ie)
    write_results(out_dir, summary, default=float)
    return summary


def _stats(ds):
    """methods, per-trial occluded MSE (eps, frac, method, trial), its RMSE with 95 % CI (lo, hi) and the
    measured occluded share (eps, frac)."""
    ds = ds.transpose("epsilon", "occlusion_fraction", "trial", "method", ...)
    occ = np.moveaxis(ds["mse_occluded"].values, 2, -1)
    rmse, lo, hi = _rmse_ci(occ)
    share = ds["occluded_share"].mean("trial").values  # the same for every epsilon
    return [str(m) for m in ds["method"].values], occ, rmse, lo, hi, share


def figures(ds) -> dict:
    """``{PNG name: Figure}`` from the opened sweep store ``ds``: heatmaps of the occluded RMSE per method
    over (epsilon, occlusion fraction); the occluded RMSE against the occlusion fraction with 95 % CI
    bands, every method at the grid epsilon closest to 0.5 and the paper's DKF at every epsilon."""
    eps, frac = ds["epsilon"].values, ds["occlusion_fraction"].values
    methods, _, rmse, lo, hi, _ = _stats(ds)
    ie = int(np.argmin(np.abs(eps - 0.5)))
    out = {}
    fig, axes = figure((3.3 * len(methods) + 1.2, 3.4), 1, len(methods), layout="constrained", sharey=True,
                       squeeze=False)
    axes = axes[0]
    vmax = np.nanmax(rmse)
    for ax, i in zip(axes, range(len(methods))):
        im = ax.imshow(rmse[..., i], origin="lower", aspect="auto", cmap="viridis", vmin=0.0, vmax=vmax)
        ax.set_xticks(range(len(frac)))
        ax.set_xticklabels([f"{f:g}" for f in frac])
        ax.set_yticks(range(len(eps)))
        ax.set_yticklabels([f"{e:g}" for e in eps])
        ax.set_xlabel("occlusion fraction")
        ax.set_title(LABELS.get(methods[i], methods[i]), fontsize=9)
        for a in range(len(eps)):
            for b in range(len(frac)):
                ax.text(b, a, f"{rmse[a, b, i]:.2f}", ha="center", va="center", fontsize=7, color="w")
    axes[0].set_ylabel("epsilon")
    fig.colorbar(im, ax=list(axes), label="occluded RMSE (m)", shrink=0.9)
    out["heatmap_rmse_occluded.png"] = fig

    fig, axes = figure((11, 4), 1, 2)
    for i, m in enumerate(methods):
        axes[0].plot(frac, rmse[ie, :, i], "-o", label=LABELS.get(m, m))
        axes[0].fill_between(frac, lo[ie, :, i], hi[ie, :, i], alpha=0.2)
    axes[0].set_title(f"epsilon = {eps[ie]:g}", fontsize=10)
    for m, style in (("event_dkf", "-"),):  # (the always-fuse DKF is within a few mm of it)
        if m not in methods:
            continue
        i = methods.index(m)
        for a, e in enumerate(eps):
            line, = axes[1].plot(frac, rmse[a, :, i], style, marker="o", ms=3,
                                 label=f"{LABELS.get(m, m)}, eps {e:g}")
            axes[1].fill_between(frac, lo[a, :, i], hi[a, :, i], alpha=0.12, color=line.get_color())
    axes[1].set_title("the paper's event-triggered DKF at every epsilon", fontsize=10)
    for ax in axes:
        ax.set_xlabel("occlusion fraction (share of the circle hidden)")
        ax.set_ylabel("occluded RMSE (m)")
        ax.axhline(0.5, color="k", lw=0.6, ls=":")
    axes[0].legend(fontsize=7)
    axes[1].legend(fontsize=7)
    fig.suptitle("walking target; bands: 95 % CI over trials; dotted: the issue's 0.5 m", fontsize=10)
    out["vs_occlusion_fraction.png"] = fig
    return out


def _report(out_dir, s, eps, frac, methods, rmse, lo, hi, share, ie):
    lines = [
        "# sweep-dkf: occluded target RMSE vs the DKF's epsilon and the occlusion fraction",
        "",
        f"{len(eps)} x {len(frac)} grid x {s['trials']} trials (seed {s['seed']}; the dkf-occlusion study's walking "
        f"variant), {s['seconds']:.1f} s ({s['sweep']['blocks_computed_now']} blocks computed in this run, "
        f"{s['sweep']['blocks_skipped']} already in the store); store `sweep.zarr` (xarray/Zarr, resumable).",
        "",
        "The occlusion fraction is the share of the circle, seen from the target, that the box hides: the box's "
        "length across the line of sight is 2 (d - hl) tan(pi f) (d = 0.9 m to its centre, hl = 0.1 m half-thickness;"
        " the dkf-occlusion study's box has f = 0.229). Measured hidden share of the quadrotor-steps after the burn-in: "
        + ", ".join(f"{f:g}: {x:.3f}" for f, x in zip(frac, share)) + ".",
        "",
        f"Occluded RMSE (m, [95 % CI]) at epsilon = {eps[ie]:g}:",
        "",
        "| occlusion fraction | " + " | ".join(LABELS.get(m, m) for m in methods) + " |",
        "|---|" + "---|" * len(methods),
    ]
    for j, f in enumerate(frac):
        lines.append(f"| {f:g} | " + " | ".join(
            f"{rmse[ie, j, i]:.3f} [{lo[ie, j, i]:.3f}, {hi[ie, j, i]:.3f}]" for i in range(len(methods))) + " |")
    for m in ("event_dkf", "always_fuse_dkf"):
        if m not in methods:
            continue
        i = methods.index(m)
        lines += ["", f"{LABELS[m]}: occluded RMSE (m) by epsilon (rows) and occlusion fraction (columns):", "",
                  "| epsilon | " + " | ".join(f"{f:g}" for f in frac) + " |", "|---|" + "---|" * len(frac)]
        for a, e in enumerate(eps):
            lines.append(f"| {e:g} | " + " | ".join(f"{rmse[a, j, i]:.3f}" for j in range(len(frac))) + " |")
    lines += ["", "Best epsilon (lowest occluded RMSE) by occlusion fraction: " + "; ".join(
        f"{LABELS[m]}: " + ", ".join(f"{f}: {e:g}" for f, e in b.items()) for m, b in s["best_epsilon_by_fraction"].items())
        + ".", "",
        "Exactly the same at every epsilon (common random numbers; they do not use epsilon, a check of the sweep, "
        "not a result): " + (", ".join(LABELS.get(m, m) for m in s["flat_in_epsilon"]) or "none") + ".", "",
        "## Figures", ""]
    lines += [f"![{f}]({f})" for f in s["figures"]]
    with open(os.path.join(out_dir, "report.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
