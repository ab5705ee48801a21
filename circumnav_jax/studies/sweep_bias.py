"""Sweep study ``sweep-bias``: relative-localization bias vs the tanh rate ``a`` and the VIO noise.

A grid over ``a`` (the modified KF's tanh(a k) rate) and ``vio_sigma`` (the simulated VIO
displacement noise per axis and step) x M trials of the relative-localization study, run by
:func:`circumnav_jax.experiment.sweep.run_sweep` into a resumable Zarr store. For the classical,
modified and bias-compensated KFs (and RLS) it writes heatmaps of the steady RMSE and of the
steady radial bias with its 95 % CI half-width, line plots against ``vio_sigma`` with
confidence bands, a Markdown table and a JSON summary. Only the modified KF depends on ``a``;
the other rows are flat in ``a`` by construction (a check, not a result).
"""

from __future__ import annotations

import os
import time

import numpy as np

from circumnav_jax.experiment import metrics, sweep
from circumnav_jax.studies.output import figure, save_all, write_results
from circumnav_jax.studies.registry import SWEEP_STUDIES

__all__ = ["run", "figures"]

LABELS = {"rls": "RLS", "kf": "KF", "modified_kf": "modified KF", "bias_compensated_kf": "bias-compensated KF"}


def run(out_dir: str, a_values=None, vio_values=None, trials: int = 100, seed: int = 0, scenario=None,
        params=None, progress: bool | None = None, trial_chunk: int = 100, scheduler=None) -> dict:
    """Run (or resume) the sweep into ``out_dir/sweep.zarr`` and write figures, report and JSON."""
    t0 = time.perf_counter()
    a_values = np.array([0.01, 0.02, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5]) if a_values is None else np.asarray(a_values, float)
    vio_values = np.array([0.0025, 0.005, 0.01, 0.02, 0.04]) if vio_values is None else np.asarray(vio_values, float)
    os.makedirs(out_dir, exist_ok=True)
    spec = sweep.SweepSpec("relative-localization", {"a": a_values, "vio_sigma": vio_values}, trials, seed,
                           grid_rows=1, trial_chunk=trial_chunk)
    store = os.path.join(out_dir, "sweep.zarr")
    r = sweep.run_sweep(spec, store, study=SWEEP_STUDIES[spec.study], scenario=scenario, params=params,
                        progress=progress, scheduler=scheduler)
    ds = sweep.open_sweep(store)
    methods, rmse, _, _, rad_m, rad_lo, rad_hi = _stats(ds)
    files = save_all(figures(ds), out_dir)
    best_a = {float(v): float(a_values[int(np.argmin(rmse[:, j, methods.index("modified_kf")]))])
              for j, v in enumerate(vio_values)}
    summary = {
        "study": "sweep-bias", "trials": trials, "seed": seed, "a": a_values.tolist(), "vio_sigma": vio_values.tolist(),
        "rmse_steady": {m: rmse[..., i].tolist() for i, m in enumerate(methods)},
        "radial_bias_steady": {m: rad_m[..., i].tolist() for i, m in enumerate(methods)},
        "best_a_for_modified_kf_by_vio_sigma": best_a,
        "store": store, "sweep": r, "figures": files, "seconds": time.perf_counter() - t0,
    }
    _report(out_dir, summary, a_values, vio_values, methods, rmse, rad_m, rad_lo, rad_hi)
    write_results(out_dir, summary)
    return summary


def _stats(ds):
    """methods, steady RMSE with its 95 % CI (lo, hi) and steady radial bias with its CI, each (a, vio, method)."""
    ds = ds.transpose("trial", "a", "vio_sigma", "method", ...)
    methods = [str(m) for m in ds["method"].values]
    rad_m, rad_lo, rad_hi = metrics.mean_ci(ds["radial_steady"].values)
    mse_m, mse_lo, mse_hi = metrics.mean_ci(ds["mse_steady"].values)
    return (methods, np.sqrt(mse_m), np.sqrt(np.maximum(mse_lo, 0)), np.sqrt(mse_hi), rad_m, rad_lo, rad_hi)


def figures(ds) -> dict:
    """``{PNG name: Figure}`` from the opened sweep store ``ds``: heatmaps of the steady RMSE and of the
    steady radial bias per method over (a, vio_sigma), and both against vio_sigma at the grid a closest
    to 0.05 with 95 % CI bands over trials."""
    a, vio = ds["a"].values, ds["vio_sigma"].values
    methods, rmse, rmse_lo, rmse_hi, rad, rad_lo, rad_hi = _stats(ds)
    out = {}
    for name, val, cmap, label in (("rmse", rmse, "viridis", "steady RMSE (m)"),
                                   ("radial_bias", rad, "RdBu", "steady radial bias (m)")):
        fig, axes = figure((4 * len(methods), 3.6), 1, len(methods), layout=None, sharey=True, squeeze=False)
        axes = axes[0]
        vmax = np.nanmax(np.abs(val)) if name == "radial_bias" else np.nanmax(val)
        vmin = -vmax if name == "radial_bias" else 0.0
        for ax, i in zip(axes, range(len(methods))):
            im = ax.imshow(val[..., i].T, origin="lower", aspect="auto", cmap=cmap, vmin=vmin, vmax=vmax,
                           extent=[a[0], a[-1], -0.5, len(vio) - 0.5])
            ax.set_yticks(range(len(vio)))
            ax.set_yticklabels([f"{v:g}" for v in vio])
            ax.set_xlabel("tanh rate a")
            ax.set_title(LABELS.get(methods[i], methods[i]))
        axes[0].set_ylabel("VIO noise sigma (m per step)")
        fig.colorbar(im, ax=list(axes), label=label, shrink=0.9)
        out[f"heatmap_{name}.png"] = fig
    # line plots against vio_sigma at the default a (closest grid value to 0.05), with 95 % CI bands
    ia = int(np.argmin(np.abs(a - 0.05)))
    fig, axes = figure((11, 4), 1, 2)
    for i, m in enumerate(methods):
        axes[0].plot(vio, rmse[ia, :, i], "-o", label=LABELS.get(m, m))
        axes[0].fill_between(vio, rmse_lo[ia, :, i], rmse_hi[ia, :, i], alpha=0.2)
        axes[1].plot(vio, rad[ia, :, i], "-o", label=LABELS.get(m, m))
        axes[1].fill_between(vio, rad_lo[ia, :, i], rad_hi[ia, :, i], alpha=0.2)
    for ax, lab in zip(axes, ("steady RMSE (m)", "steady radial bias (m)")):
        ax.set_xscale("log")
        ax.set_xlabel("VIO noise sigma (m per step)")
        ax.set_ylabel(lab)
    axes[1].axhline(0, color="k", lw=0.6)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"a = {a[ia]:.3g}; bands: 95 % CI over trials")
    out["vs_vio_sigma.png"] = fig
    return out


def _cut_text(methods, rad_a):
    """How much the modified and bias-compensated KFs cut the classical KF's |radial bias| (range over VIO sigma)."""
    if not {"kf", "modified_kf", "bias_compensated_kf"} <= set(methods):
        return "see the table"
    kf = np.abs(rad_a[:, methods.index("kf")])
    out = []
    for m in ("modified_kf", "bias_compensated_kf"):
        cut = 100 * (1 - np.abs(rad_a[:, methods.index(m)]) / kf)
        out.append(f"the {LABELS[m]} cuts its magnitude by {cut.min():.0f}-{cut.max():.0f} %")
    return " and ".join(out)


def _report(out_dir, s, a, vio, methods, rmse, rad, rad_lo, rad_hi):
    ia = int(np.argmin(np.abs(a - 0.05)))
    lines = [
        "# sweep-bias: relative-localization bias vs tanh rate a and VIO noise",
        "",
        f"{len(a)} x {len(vio)} grid x {s['trials']} trials (seed {s['seed']}), {s['seconds']:.1f} s; store `sweep.zarr` "
        "(xarray/Zarr, resumable).",
        "",
        f"Steady radial bias (m, mean [95 % CI]) at a = {a[ia]:.3g}:",
        "",
        "| VIO sigma | " + " | ".join(LABELS.get(m, m) for m in methods) + " |",
        "|---|" + "---|" * len(methods),
    ]
    for j, v in enumerate(vio):
        lines.append(f"| {v:g} | " + " | ".join(
            f"{rad[ia, j, i]:+.3f} [{rad_lo[ia, j, i]:+.3f}, {rad_hi[ia, j, i]:+.3f}]" for i in range(len(methods))) + " |")
    lines += ["", "After the 30 s burn-in, tanh(a k) is above 0.99 for every a >= 0.01 (k >= 300), so a shapes only the "
              "transient and the steady numbers are nearly flat in a. The VIO noise drives the bias: the classical "
              "KF's inward bias grows with it (errors in variables); " + _cut_text(methods, rad[ia]) + ".", "",
              "Best a for the modified KF (lowest steady RMSE) by VIO sigma: "
              + ", ".join(f"{v:g}: {b:.3g}" for v, b in s["best_a_for_modified_kf_by_vio_sigma"].items()) + ".", "",
              "## Figures", ""]
    lines += [f"![{f}]({f})" for f in s["figures"]]
    with open(os.path.join(out_dir, "report.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
