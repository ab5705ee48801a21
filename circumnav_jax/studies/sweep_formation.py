"""Sweep study ``sweep-formation``: formation error vs the controller gains.

Two grids x M trials of the circumnavigation study's main scenario (three quadrotors, the
walking target past four trees, slot 1 failing at 60 s; target filter: event-triggered DKF +
covariance intersection), each run by :func:`circumnav_jax.experiment.sweep.run_sweep` into its own
resumable Zarr store:

* ``kp_kv``: the PD gains kp, kv of the formation controller's u1 (default 1.5, 1.5);
* ``krho_u1``: the radius gain k_rho of u2 and the saturation bound U1 of u1 (default 0.3, 2;
  U1 from 0.25: a first run with U1 = 1, 2, 3, 4 gave the same radius RMS, spacing error and
  success to every printed digit, so the bound hardly binds above 1 m/s^2 in this scenario).

Metrics are the study's (:mod:`circumnav_jax.studies.circumnavigation`): radius error RMS
(live quadrotors after 30 s), spacing error (mean over the steady steps of the largest
|gap - 360/N|), success rate (re-formed within 30 s of the failure, minimum separation above
0.5 m, radius RMS below 0.35 m, target RMSE below 0.5 m), and the target-estimate RMSE. It
writes heatmaps (radius RMS, spacing error, success) per grid, Markdown tables with 95 % CIs
and a JSON summary. The same compiled function serves both grids (same block shape).
"""

from __future__ import annotations

import json
import os
import time

import numpy as np

from circumnav_jax.experiment import metrics, sweep
from circumnav_jax.studies.output import figure, save_all, write_results
from circumnav_jax.studies.registry import SWEEP_STUDIES

__all__ = ["run", "figures", "GRIDS"]

GRIDS = {
    "kp_kv": {"kp": np.array([0.5, 1.0, 1.5, 2.5]), "kv": np.array([0.5, 1.0, 1.5, 2.5])},
    "krho_u1": {"k_rho": np.array([0.1, 0.3, 0.6, 1.0]), "U1": np.array([0.25, 0.5, 1.0, 2.0])},
}
LABELS = {"kp": "kp", "kv": "kv", "k_rho": "k_rho", "U1": "U1 (m/s^2)"}


def _grid_summary(ds) -> dict:
    """Per grid point (x, y): radius RMS, spacing error, success, target RMSE with 95 % CIs."""
    x = lambda v: np.moveaxis(ds[v].values[..., 0], 2, 0)  # (trial, a, b); method ci_dkf
    rad, rad_lo, rad_hi = metrics.rmse_ci(x("radius_rms") ** 2)
    sp, sp_lo, sp_hi = metrics.mean_ci(x("spacing_mean"))
    su, su_lo, su_hi = metrics.mean_ci(x("success"))
    tg, tg_lo, tg_hi = metrics.rmse_ci(x("target_mse"))
    reform = x("reform")
    return {"radius_rms": rad, "radius_rms_lo": rad_lo, "radius_rms_hi": rad_hi,
            "spacing": sp, "spacing_lo": sp_lo, "spacing_hi": sp_hi,
            "success": su, "success_lo": np.clip(su_lo, 0, 1), "success_hi": np.clip(su_hi, 0, 1),
            "target_rmse": tg, "target_rmse_lo": tg_lo, "target_rmse_hi": tg_hi,
            "reform_median": np.median(reform, 0), "min_sep": x("min_sep").min(0)}


def run(out_dir: str, grids: dict | None = None, trials: int = 32, seed: int = 0, scenario=None, params=None,
        progress: bool | None = None, trial_chunk: int = 32, scheduler=None) -> dict:
    """Run (or resume) both sweeps into ``out_dir/<grid>.zarr`` and write figures, report and JSON.

    grids: {name: {param_x: values, param_y: values}} (default :data:`GRIDS`)."""
    t0 = time.perf_counter()
    grids = GRIDS if grids is None else grids
    os.makedirs(out_dir, exist_ok=True)
    results, files, sweeps = {}, [], {}
    for gname, grid in grids.items():
        (px, vx), (py, vy) = [(n, np.asarray(v, float)) for n, v in grid.items()]
        spec = sweep.SweepSpec("circumnavigation", {px: vx, py: vy}, trials, seed, grid_rows=1,
                               trial_chunk=trial_chunk)
        store = os.path.join(out_dir, f"{gname}.zarr")
        sweeps[gname] = sweep.run_sweep(spec, store, study=SWEEP_STUDIES[spec.study], scenario=scenario,
                                        params=params, progress=progress, scheduler=scheduler)
        ds = sweep.open_sweep(store)
        s = _grid_summary(ds)
        defaults = json.loads(ds.attrs["defaults"])
        best = np.unravel_index(int(np.argmin(np.where(s["success"] >= np.max(s["success"]) - 1e-12,
                                                        s["spacing"], np.inf))), s["spacing"].shape)
        results[gname] = {
            "params": [px, py], px: vx.tolist(), py: vy.tolist(), "defaults": defaults, "store": store,
            **{k: np.asarray(v).tolist() for k, v in s.items()},
            "best": {px: float(vx[best[0]]), py: float(vy[best[1]]), "spacing_err_deg": float(s["spacing"][best]),
                     "radius_rms": float(s["radius_rms"][best]), "success_rate": float(s["success"][best])},
        }
        files += save_all(figures(ds, gname), out_dir)
    summary = {"study": "sweep-formation", "trials": trials, "seed": seed, "target_filter": "ci_dkf",
               "grids": results, "sweeps": sweeps, "figures": files, "seconds": time.perf_counter() - t0}
    _report(out_dir, summary)
    write_results(out_dir, summary, default=float)
    return summary


def figures(ds, gname: str) -> dict:
    """``{"heatmap_<gname>.png": Figure}`` from the opened store ``ds`` of grid ``gname``: radius error
    RMS, spacing error and success rate over the two swept gains (red square: the defaults)."""
    px, py = [d for d in ds["success"].dims if d not in ("trial", "method")]
    vx, vy = ds[px].values, ds[py].values
    s, defaults = _grid_summary(ds), json.loads(ds.attrs["defaults"])
    fig, axes = figure((13, 3.8), 1, 3)
    for ax, (key, label, cmap, fmt, vmin, vmax) in zip(axes, (
            ("radius_rms", "radius error RMS (m)", "viridis", "{:.2f}", 0.0, None),
            ("spacing", "spacing error (deg)", "viridis", "{:.1f}", 0.0, None),
            ("success", "success rate", "RdYlGn", "{:.2f}", 0.0, 1.0))):
        val = s[key]
        im = ax.imshow(val.T, origin="lower", aspect="auto", cmap=cmap, vmin=vmin,
                       vmax=vmax if vmax is not None else np.nanmax(val))
        for a in range(len(vx)):
            for b in range(len(vy)):
                ax.text(a, b, fmt.format(val[a, b]), ha="center", va="center", fontsize=7, color="k" if
                        key == "success" else "w")
        ax.set_xticks(range(len(vx)))
        ax.set_xticklabels([f"{v:g}" for v in vx])
        ax.set_yticks(range(len(vy)))
        ax.set_yticklabels([f"{v:g}" for v in vy])
        ax.set_xlabel(LABELS.get(px, px))
        ax.set_ylabel(LABELS.get(py, py))
        if px in defaults and py in defaults and defaults[px] in vx and defaults[py] in vy:
            ax.plot(list(vx).index(defaults[px]), list(vy).index(defaults[py]), "s", mfc="none", mec="r", ms=16)
        fig.colorbar(im, ax=ax, label=label, shrink=0.9)
    fig.suptitle(f"circumnavigation with a failure at 60 s: {px} x {py} (red square: the default)", fontsize=10)
    return {f"heatmap_{gname}.png": fig}


def _report(out_dir, s):
    lines = ["# sweep-formation: formation error vs the controller gains", "",
             f"Circumnavigation study's main scenario (3 quadrotors, walking target, one failing at 60 s; target "
             f"filter: event-triggered DKF + CI), {s['trials']} trials per grid point (seed {s['seed']}), "
             f"{s['seconds']:.1f} s ({sum(r['blocks_computed_now'] for r in s['sweeps'].values())} blocks computed in "
             f"this run, {sum(r['blocks_skipped'] for r in s['sweeps'].values())} already in the stores); stores "
             "`<grid>.zarr` (xarray/Zarr, resumable).", ""]
    for gname, g in s["grids"].items():
        px, py = g["params"]
        vx, vy = g[px], g[py]
        lines += [f"## {px} x {py}", "",
                  f"Radius error RMS (m) [95 % CI], spacing error (deg) [95 % CI], success rate; rows {px}, "
                  f"columns {py} (defaults {px} = {g['defaults'].get(px)}, {py} = {g['defaults'].get(py)}):", "",
                  f"| {px} \\ {py} | " + " | ".join(f"{v:g}" for v in vy) + " |", "|---|" + "---|" * len(vy)]
        for a, x in enumerate(vx):
            cells = []
            for b in range(len(vy)):
                cells.append(f"{g['radius_rms'][a][b]:.3f} [{g['radius_rms_lo'][a][b]:.3f}, "
                             f"{g['radius_rms_hi'][a][b]:.3f}]; {g['spacing'][a][b]:.1f} "
                             f"[{g['spacing_lo'][a][b]:.1f}, {g['spacing_hi'][a][b]:.1f}] deg; "
                             f"{100 * g['success'][a][b]:.0f} %")
            lines.append(f"| {x:g} | " + " | ".join(cells) + " |")
        b = g["best"]
        lines += ["", f"Lowest spacing error among the points with the highest success rate: {px} = {b[px]:g}, "
                  f"{py} = {b[py]:g} ({b['spacing_err_deg']:.1f} deg, radius RMS {b['radius_rms']:.3f} m, success "
                  f"{100 * b['success_rate']:.0f} %).", "", f"![heatmap_{gname}.png](heatmap_{gname}.png)", ""]
    with open(os.path.join(out_dir, "report.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
