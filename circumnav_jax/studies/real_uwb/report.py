"""Figures (matplotlib Figures, saved as PNG) and the Markdown report of the real-uwb study (:func:`figures`,
:func:`write_figures`, :func:`write_report`).

Every comparative sentence of the report is computed from the summary (no fixed claims).
"""

from __future__ import annotations

import math
import os
import re

import numpy as np

from circumnav_jax.studies.output import figure, save_all
from circumnav_jax.studies.real_uwb.setup import LABELS, METHODS

__all__ = ["COLORS", "SHORT", "figures", "write_figures", "write_report"]

COLORS = {"rls": "tab:orange", "kf": "tab:blue", "modified_kf": "tab:green", "bias_compensated_kf": "tab:red",
          "range_ekf": "tab:purple"}
SHORT = {"rls": "RLS", "kf": "KF", "modified_kf": "mod. KF", "bias_compensated_kf": "bias-comp. KF",
         "range_ekf": "range EKF"}


def _vio_sigma(s):
    """The simulated VIO noise std per period per axis per drone, from the design line (None if absent)."""
    m = re.search(r"std ([0-9.eE+-]+) m", s.get("design", {}).get("vio", ""))
    return float(m.group(1)) if m else None


def _dead_reckoning_err(p0, t_rel, vio_sigma, period, n=4000):
    """Dead reckoning's error ||-p0 + w(t)|| (x_hat_0 = 0 at the first range, then VIO only; w the
    relative Brownian VIO error since the first range, std sqrt(2) vio_sigma per period per axis):
    its mean and 5-95 % band over n draws of the study's VIO model."""
    sd = np.sqrt(2.0 * np.maximum(t_rel, 0.0) / period) * vio_sigma
    z = np.random.default_rng(0).standard_normal((n, 1, 2))
    e = np.linalg.norm(-p0[None, None, :] + sd[None, :, None] * z, axis=-1)
    return e.mean(0), np.percentile(e, 5, axis=0), np.percentile(e, 95, axis=0)


def write_figures(out_dir, first, names, arrays, grid_t, s) -> list[str]:
    """Save :func:`figures` as PNGs in ``out_dir``; returns their names."""
    return save_all(figures(first, names, arrays, grid_t, s), out_dir)


def figures(first, names, arrays, grid_t, s) -> dict:
    """``{PNG name: Figure}``: xy estimates of the first pair, error vs time per pair, the range-error
    histogram, RMSE vs simulation and paper, the variants' RMSE, the NEES per method.

    first: the headline run's outputs for the first chunk of seeds: {method: {"err_t": (S, P, M),
    "p_hat": (S, P, M, 2), ...}, "posterior", "vio_only", "start": (S, P) (s after the first range)};
    s: the summary."""
    out = {}
    grid_t = np.asarray(grid_t, float)
    period = float(np.nanmedian(np.diff(grid_t[0])))
    start = np.asarray(first["start"], float)
    n_seeds = start.shape[0]

    # (1) xy estimates of the first pair (seed 0): the grid posterior until the start, then each filter
    p = 0
    gv, t_rel = arrays.grid_valid[p], grid_t[p] - arrays.ev_t[p, 0]
    st = start[0, p] if np.isfinite(start[0, p]) else np.inf
    fig, axes = figure((12, 6), 1, 2)
    for ax, steady in zip(axes, (False, True)):
        g = arrays.grid_steady[p] if steady else gv
        truth = arrays.grid_p_true[p][g]
        ax.plot(truth[:, 0], truth[:, 1], "k-", lw=2, label="motion capture")
        ev = arrays.ev_valid[p] & (arrays.ev_steady[p] if steady else True)
        ax.plot(arrays.ev_p_true[p][ev][:, 0], arrays.ev_p_true[p][ev][:, 1], "ko", ms=3, label="at the ranges")
        before = g & (t_rel < st)
        if before.any():
            ph = first[METHODS[0]]["p_hat"][0, p][before]  # before the start every method reports the posterior
            ax.plot(ph[:, 0], ph[:, 1], color="gray", ls="--", lw=1.2, label="grid posterior (before the start)")
        after = g & (t_rel >= st)
        for m in METHODS:
            ph = first[m]["p_hat"][0, p][after]
            ax.plot(ph[:, 0], ph[:, 1], color=COLORS[m], lw=0.9, alpha=0.85, label=LABELS[m])
        if after.any():
            ax.plot(*first[METHODS[0]]["p_hat"][0, p][after][0], "k^", ms=8, label="filter start")
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title(f"from {s['burn_in_s']:g} s after the first range (steady)" if steady else "whole run", fontsize=9)
    axes[0].legend(fontsize=7, loc="best")
    fig.suptitle(f"{names[p]}: relative position $p_{{ij}} = p_i - p_j$ from real ranges vs motion capture "
                 f"(VIO seed 0; start {st:.1f} s after the first range)", fontsize=10)
    out[f"xy_estimates_{names[p]}.png"] = fig

    # (2) error against time per pair: mean and 5-95 % band over seeds, dead reckoning, start and steady lines
    vs = _vio_sigma(s)
    fig, axes = figure((10, 3.0 * len(names)), len(names), 1, sharex=True, squeeze=False)
    for q, nm in enumerate(names):
        ax = axes[q, 0]
        g = arrays.grid_valid[q]
        t = grid_t[q][g] - arrays.ev_t[q, 0]
        for m in METHODS:
            e = first[m]["err_t"][:, q][:, g]
            ax.plot(t, e.mean(0), color=COLORS[m], lw=1, label=LABELS[m])
            if e.shape[0] > 1:
                lo, hi = np.percentile(e, [5, 95], axis=0)
                ax.fill_between(t, lo, hi, color=COLORS[m], alpha=0.12, lw=0)
        if vs is not None:
            mu, lo, hi = _dead_reckoning_err(arrays.ev_p_true[q, 0], t, vs, period)
            ax.plot(t, mu, "k:", lw=1.2, label="dead reckoning (VIO only)")
            ax.fill_between(t, lo, hi, color="k", alpha=0.06, lw=0)
        ev = arrays.ev_valid[q]
        te = arrays.ev_t[q][ev] - arrays.ev_t[q, 0]
        ax.plot(te, np.full_like(te, 0.012), "k|", ms=7, label="ranges")
        ss = s["pairs"][nm]["start_s"]
        if math.isfinite(ss):
            ax.axvline(ss, color="tab:brown", lw=1.2, label="filter start (median over seeds)")
        ax.axvline(s["burn_in_s"], color="gray", ls="--", lw=1, label="steady from")
        ax.set_yscale("log")
        top = max(float(np.nanmax(first[m]["err_t"][:, q][:, g])) for m in METHODS)
        ax.set_ylim(0.01, (15 if q == 0 else 2) * max(top, float(np.nanmax(mu)) if vs is not None else 0.0))
        ax.set_ylabel("$\\|\\hat p_{ij} - p_{ij}\\|$ (m)")
        ax.set_title(f"{nm} (start {ss:.1f} s, started in {100 * s['pairs'][nm]['started_share']:.0f} % of seeds)",
                     fontsize=9)
        if q == 0:
            ax.legend(fontsize=7, ncol=3, loc="upper right")
    axes[-1, 0].set_xlabel("time after the pair's first range (s)")
    fig.suptitle(f"Error against time, real ranges (mean and 5-95 % band over {n_seeds} VIO seeds)", fontsize=10)
    out["error_vs_time.png"] = fig

    # (3) range error histogram
    fig, ax = figure((7.5, 4.5), dpi=120)
    errs = [arrays.ev_d[q][arrays.ev_valid[q]] - arrays.ev_gt[q][arrays.ev_valid[q]] for q in range(len(names))]
    lo_b = min(-0.6, min(float(e.min()) for e in errs))
    hi_b = max(1.0, max(float(e.max()) for e in errs))
    bins = np.linspace(lo_b, hi_b, 33)
    ax.hist(errs, bins=bins, stacked=True, label=names, alpha=0.8)
    allr = s["range_error"]["all"]
    x = np.linspace(lo_b, hi_b, 300)
    n = sum(len(e) for e in errs)
    rsg = allr["robust_sigma"]
    pdf = np.exp(-0.5 * ((x - allr["median"]) / rsg) ** 2) / (rsg * np.sqrt(2 * np.pi))
    ax.plot(x, pdf * n * (bins[1] - bins[0]), "k--", lw=1.2, label=f"Gaussian, robust sigma {rsg:.3f} m")
    for v in (-0.5, 0.5):
        ax.axvline(v, color="gray", ls=":", lw=1)
    ax.set_xlabel("range - gt_range (m)")
    ax.set_ylabel("ranges")
    ax.set_title(f"Real drone-to-drone UWB range error ({n} ranges; mean {allr['mean']:+.3f}, std {allr['std']:.3f}, "
                 f"skew {allr['skewness']:.2f})", fontsize=9)
    ax.legend(fontsize=8)
    out["range_error_hist.png"] = fig

    # (4) RMSE: real data beside the simulation's Table I and the paper
    sim, paper = s["simulation_table_i"], s["paper_rmse_real_flights"]
    fig, ax = figure((9, 4.5), dpi=120)
    xs, w = np.arange(len(METHODS)), 0.2
    for gi, (lab, k, col) in enumerate((("real, whole run", "rmse", "tab:cyan"),
                                        ("real, steady", "rmse_steady", "tab:blue"))):
        vals = np.array([s[k][m] for m in METHODS])
        ci = np.array([s[k + "_ci"][m] for m in METHODS])
        ax.bar(xs + (gi - 1.5) * w, vals, w, yerr=[vals - ci[:, 0], ci[:, 1] - vals], capsize=2, label=lab, color=col)
    for gi, (lab, k, col) in enumerate((("simulation, whole run", "rmse", "tab:gray"),
                                        ("simulation, steady", "rmse_steady", "silver"))):
        idx = [i for i, m in enumerate(METHODS) if m in sim[k]]
        ax.bar(xs[idx] + (gi + 0.5) * w, [sim[k][METHODS[i]] for i in idx], w, label=lab, color=col)
    idx = [i for i, m in enumerate(METHODS) if m in paper]
    ax.plot(xs[idx], [paper[METHODS[i]] for i in idx], "k*", ms=10, ls="none", label="paper (real flights)")
    ax.set_xticks(xs)
    ax.set_xticklabels([SHORT[m] for m in METHODS])
    ax.set_ylabel("RMSE (m); real: 95 % CI over VIO seeds")
    ax.set_title("Table I: real ranges (pooled over pairs) vs simulation vs paper (range EKF: real only)", fontsize=10)
    ax.legend(fontsize=8)
    out["rmse_vs_simulation.png"] = fig

    # (5) variants: steady RMSE per method
    var = s["variants"]
    vn = list(var)
    fig, ax = figure((11, 4.8), dpi=120)
    w = 0.8 / len(METHODS)
    for i, m in enumerate(METHODS):
        vals = np.array([var[v]["rmse_steady"][m] for v in vn])
        ci = np.array([var[v]["rmse_steady_ci"][m] for v in vn])
        ax.bar(np.arange(len(vn)) + (i - (len(METHODS) - 1) / 2) * w, vals, w, color=COLORS[m], label=LABELS[m],
               yerr=[np.maximum(vals - ci[:, 0], 0), np.maximum(ci[:, 1] - vals, 0)], capsize=1.5)
    ax.axhline(s["dead_reckoning"]["steady"], color="k", ls=":", lw=1, label="dead reckoning (headline VIO)")
    ax.set_xticks(np.arange(len(vn)))
    ax.set_xticklabels([v.replace("_", "\n") for v in vn], fontsize=8)
    ax.set_yscale("log")
    ax.set_ylabel("steady RMSE (m), pooled over pairs")
    ax.set_title("Variants of the real-data run (same VIO draws; 95 % CI over seeds)", fontsize=10)
    ax.legend(fontsize=7, ncol=3)
    out["variants_rmse.png"] = fig

    # (6) NEES per method: pooled ANEES, per pair, per seed and pair; the consistent value 2
    fig, ax = figure((8, 4.5), dpi=120)
    rng = np.random.default_rng(1)
    for i, m in enumerate(METHODS):
        ax.bar(i, s["anees"][m], 0.6, color=COLORS[m], alpha=0.5, label="pooled" if i == 0 else None)
        v = np.asarray(first[m]["nees_steady"], float).ravel()
        ax.plot(i + rng.uniform(-0.2, 0.2, v.size), v, "k.", ms=3, alpha=0.5,
                label="one seed, one pair" if i == 0 else None)
        for q, nm in enumerate(names):
            ax.plot(i + 0.25, s["pairs"][nm][m]["anees_steady"], "ox^sdv"[q % 6], color="k", mfc="none", ms=6,
                    label=nm if i == 0 else None)
    ax.axhline(2.0, color="k", ls="--", lw=1, label="2 (consistent, 2 dof)")
    ax.set_xticks(range(len(METHODS)))
    ax.set_xticklabels([SHORT[m] for m in METHODS])
    ax.set_yscale("log")
    ax.set_ylabel("NEES of the position, steady part")
    ax.set_title("Consistency on real data (time means of correlated 10 Hz samples: no chi-square band)", fontsize=9)
    ax.legend(fontsize=7)
    out["nees.png"] = fig
    return out


def _f(v, nd=2):
    return "-" if v is None or not math.isfinite(v) else f"{v:.{nd}f}"


def _fci(v, ci, nd=2):
    return f"{_f(v, nd)} [{_f(ci[0], nd)}, {_f(ci[1], nd)}]"


def _order(d: dict, methods=METHODS) -> str:
    return " < ".join(SHORT[m] for m in sorted(methods, key=lambda m: d[m]))


def _delta(var: dict, base: dict, key="rmse_steady") -> str:
    """'KF +0.11 m (+40 %), ...': a variant's change of ``key`` against the headline, per method."""
    return ", ".join(f"{SHORT[m]} {var[key][m] - base[key][m]:+.3f} m ({100 * (var[key][m] / base[key][m] - 1):+.0f} %)"
                     for m in METHODS)


def write_report(out_dir, s) -> str:
    names = list(s["pairs"])
    rs, sim, paper = s["range_error"], s["simulation_table_i"], s["paper_rmse_real_flights"]
    dr, drci = s["dead_reckoning"], s["dead_reckoning_ci"]
    d = s["design"]
    L = [
        f"# Relative localization on real UWB ranges: `{s['experiment']}`",
        "",
        f"Data: experiment `{s['experiment']}` from `{s['data_dir']}` (MILUV layout). {s['seeds']} VIO-noise seeds "
        f"(seed {s['seed']}), {s['dtype']}, wall time {s['seconds']:.1f} s (compile included). Whole run = from a "
        f"pair's first range; steady = from {s['burn_in_s']:g} s after it. Intervals: {d['ci']}.",
        "",
        "## The real ranges",
        "",
        "| pair | ranges | rate (Hz) | median / max gap (s) | median / max displacement between ranges (m) | "
        "error mean (m) | std | robust sigma | skewness | share abs(error) > 0.5 m | beyond 3 robust sigma | "
        "tag height difference (m) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for nm in names + ["all"]:
        r = rs[nm]
        disp = (f"{r['event_displacement_median_m']:.2f} / {r['event_displacement_max_m']:.2f}"
                if "event_displacement_median_m" in r else "-")
        hh = r.get("relative_height_range_m")
        L.append(f"| {nm} | {r['n']} | {r['rate_hz']:.2f} | {r['median_interval_s']:.2f} / {r['max_interval_s']:.2f} | "
                 f"{disp} | {r['mean']:+.3f} | {r['std']:.3f} | {r['robust_sigma']:.3f} | {r['skewness']:.2f} | "
                 f"{100 * r['outlier_share']:.1f} % | {100 * r['beyond_3_robust_sigma_share']:.1f} % | "
                 + (f"{hh[0]:+.2f} .. {hh[1]:+.2f}" if hh else "-") + " |")
    fp = s.get("fixed_period_usable_updates", {})
    L += ["", "Error = calibrated `range` - `gt_range` (3-D, tag to tag). Planar errors after removing the known height: "
          f"pooled mean {rs['all']['planar_mean']:+.3f} m, robust sigma {rs['all']['planar_robust_sigma']:.3f} m. "
          f"The drones take off at about {s.get('takeoff_s', float('nan')):.0f} s."]
    if fp:
        L[-1] += (" A fixed 0.1 s filter step that needs a range at this step and the previous one would update "
                  + "; ".join(f"{nm} {fp[nm]['usable_updates']} times of {fp[nm]['event_driven_updates']}" for nm in names)
                  + ": hence filters that take each range when it arrives.")
    L += [
        "", "## Design", "",
        f"- **Filter clock**: {d['filter_clock']}. The classical and modified KFs keep the paper's y (one VIO step of "
        "lag); the bias-compensated KF uses p_k'a_k minus its bias term; RLS regresses the position at the start "
        "(theta) with a per-period forgetting factor; the **range EKF** (baseline, not in the paper) moves p by the "
        "VIO displacement and updates on h(p) = ||p + l|| at each range.",
        f"- **Ranges**: {d['ranges']}. The KFs' and RLS's y row has the variance Sigma*_0 + sigma_range "
        "(d_k^2 + d_m^2), the range EKF's range sigma_range; the Huber weight inflates it in proportion to the "
        "normalised innovation beyond its threshold (gated ranges: the headline table).",
        f"- **Initialisation**: {d['initialisation']}; before the start the pair's estimate is the posterior mean "
        "moved by the VIO (Student-t range errors, VIO drift in the scale). The paper's x_hat_0 = 0 is the "
        "`paper_start` variant.",
        f"- **Noise**: {d['noise']}"
        + (". Each pair's Q, Sigma*, Sigma_delta and range variance maximise the marginal likelihood of the other "
           "pairs' ranges (prediction-error decomposition, optax Adam on the log-variances, from the a-priori values)"
           if d["noise"].startswith("fitted") else "")
        + "; the a-priori values (`setup.prior_event_params`) are the `prior_noise` variant.",
        f"- **VIO**: {d['vio']} (the sample has no VIO).",
        f"- **Metric**: {d['evaluation']}; pooled RMSE = sqrt of the mean over pairs of the per-pair MSE; dead "
        "reckoning = x_hat_0 = 0 at the first range, then VIO only; ANEES = mean position NEES (2 dof) in the steady "
        "part once the filter has started.",
        "", "## Headline", "",
        "| method | whole-run RMSE (m) [95 % CI] | steady RMSE (m) [95 % CI] | radial bias steady (m) | ANEES steady | "
        "range updates / gated (mean per pair) |", "|---|---|---|---|---|---|",
    ]
    for m in METHODS:
        up = np.mean([s["pairs"][nm][m]["updates"] for nm in names])
        ga = np.mean([s["pairs"][nm][m]["gated"] for nm in names])
        L.append(f"| {LABELS[m]} | {_fci(s['rmse'][m], s['rmse_ci'][m])} | {_fci(s['rmse_steady'][m], s['rmse_steady_ci'][m])}"
                 f" | {s['radial_bias_steady'][m]:+.3f} | {s['anees'][m]:.3g} | {up:.1f} / {ga:.1f} |")
    L += [f"| dead reckoning (VIO only, x_hat_0 = 0) | {_fci(dr['whole'], drci['whole'])} | "
          f"{_fci(dr['steady'], drci['steady'])} | - | - | 0 |",
          f"| grid posterior only (no filter) | {_f(s['posterior_only']['whole'])} | {_f(s['posterior_only']['steady'])}"
          " | - | - | - |",
          "", "## Table I side by side", "",
          "| method | paper (real flights) | simulation, whole run | simulation, steady | **real, whole run** | "
          "**real, steady** |", "|---|---|---|---|---|---|"]
    for m in METHODS:
        L.append(f"| {LABELS[m]} | {_f(paper.get(m))} | {_f(sim['rmse'].get(m))} | {_f(sim['rmse_steady'].get(m))} | "
                 f"{_fci(s['rmse'][m], s['rmse_ci'][m])} | {_fci(s['rmse_steady'][m], s['rmse_steady_ci'][m])} |")
    L += ["", f"Simulation: {sim['source']} (nothing re-run; the range EKF is not in it).", "",
          "| ranking (best first) | whole run | steady |", "|---|---|---|",
          f"| paper (real flights) | {_order(paper, list(paper))} | - |",
          f"| simulation | {' < '.join(SHORT[m] for m in sim['ranking'])} | "
          f"{' < '.join(SHORT[m] for m in sim['ranking_steady'])} |",
          f"| **real, pooled** | {' < '.join(SHORT[m] for m in s['ranking'])} | "
          f"{' < '.join(SHORT[m] for m in s['ranking_steady'])} |"]
    for nm in names:
        L.append(f"| real, {nm} | {' < '.join(SHORT[m] for m in s['pairs'][nm]['ranking'])} | "
                 f"{' < '.join(SHORT[m] for m in s['pairs'][nm]['ranking_steady'])} |")
    L += ["", "## Per pair", "",
          "| | " + " | ".join(f"{nm} whole | {nm} steady" for nm in names) + " |", "|---|" + "---|" * (2 * len(names))]
    for m in METHODS + ("posterior", "vio_only"):
        lab = {"posterior": "grid posterior only", "vio_only": "dead reckoning"}.get(m, LABELS.get(m, m))
        L.append(f"| {lab} | " + " | ".join(f"{_fci(s['pairs'][nm][m]['rmse'], s['pairs'][nm][m]['rmse_ci'])} | "
                                             f"{_fci(s['pairs'][nm][m]['rmse_steady'], s['pairs'][nm][m]['rmse_steady_ci'])}"
                                             for nm in names) + " |")
    L += ["", "| pair | ranges | filter start (s after the first range, median) | seeds started | "
          + " | ".join(f"{SHORT[m]} ANEES / radial bias (m)" for m in METHODS) + " |", "|---|---|---|---|" + "---|" * len(METHODS)]
    for nm in names:
        p = s["pairs"][nm]
        L.append(f"| {nm} | {p['events']} | {_f(p['start_s'], 1)} | {100 * p['started_share']:.0f} % | "
                 + " | ".join(f"{p[m]['anees_steady']:.3g} / {p[m]['radial_bias_steady']:+.3f}" for m in METHODS) + " |")
    L += ["", "## Paired differences", "", "Over seeds, pooled RMSE (same VIO draws):", "",
          "| difference | whole run: mean [95 % CI], p | steady: mean [95 % CI], p |", "|---|---|---|"]
    for a, b, w, st in _paired_rows(s["paired"]):
        L.append(f"| {SHORT.get(a, a)} - {SHORT.get(b, b)} | {_pd(w)} | {_pd(st)} |")
    var = s["variants"]
    L += ["", "## Variants", "", "Same VIO draws; pooled over pairs; RMSE whole / steady (m).", "",
          "| variant | " + " | ".join(SHORT[m] for m in METHODS) + " | ranking steady |", "|---|" + "---|" * (len(METHODS) + 1)]
    for vn, v in var.items():
        L.append(f"| **{vn}**: {v['description']} | " + " | ".join(f"{_f(v['rmse'][m])} / {_f(v['rmse_steady'][m])}"
                                                                 for m in METHODS)
                 + f" | {' < '.join(SHORT[m] for m in v['ranking_steady'])} |")
    L += _noise_section(s["noise"], names)
    L += ["", _discussion(s), "", "## Figures", ""]
    L += [f"![{f}]({f})" for f in s.get("figures", [])]
    L += ["", f"Reproduce: `circumnav study real-uwb --trials {s['seeds']} --seed {s['seed']} --data {s['data_dir']} "
          f"--experiment {s['experiment']} --out DIR`"
          + ("" if d["noise"].startswith("fitted") else " (this run: `StudyConfig(noise=%r)`)"
             % (d["noise"][5:] if d["noise"].startswith("file ") else d["noise"])) + ".", ""]
    path = os.path.join(out_dir, "report.md")
    with open(path, "w") as f:
        f.write("\n".join(L))
    return path


def _paired_rows(paired: dict):
    """[(a, b, whole, steady)] from the keys '{a}_minus_{b}_rmse' / '{a}_minus_{b}_rmse_steady'."""
    rows = {}
    for k, v in paired.items():
        steady = k.endswith("_rmse_steady")
        base = k[: -len("_rmse_steady")] if steady else k[: -len("_rmse")]
        a, _, b = base.partition("_minus_")
        rows.setdefault((a, b), [None, None])[int(steady)] = v
    return [(a, b, w, st) for (a, b), (w, st) in rows.items()]


def _pd(v):
    if v is None:
        return "-"
    sg = [f"{x:+.3f}" if math.isfinite(x) else "-" for x in v["ci"]]
    return (f"{v['mean']:+.3f} [{sg[0]}, {sg[1]}], "
            + (f"{v['p_value']:.2g}" if math.isfinite(v["p_value"]) else "-"))


def _noise_section(noise: dict, names) -> list:
    if "per_pair" not in noise:
        return ["", "## Noise", "", f"Source: {noise.get('source', '?')} (no fit in this run)."]
    prior = noise.get("prior", {})
    L = ["", "## Fitted noise", "",
         f"Source: {noise['source']}; {noise.get('held_out', '')}. Variances: q_*, sigma_star_xi and sigma_delta "
         "per 0.1 s period, sigma_range (m^2) per range, sigma_star_y = Sigma*_0 (m^4); the a-priori value beside. "
         "Loss: the fit's objective on the column pair's training pairs (the others), minus the mean log-likelihood "
         "per innovation after the start, before -> after the fit.", "",
         "| method | field | prior | " + " | ".join(names) + " |", "|---|---|---|" + "---|" * len(names)]
    for m in METHODS:
        fields = list(noise["per_pair"][names[0]].get(m, {}))
        for fld in fields:
            L.append(f"| {SHORT[m]} | {fld} | {prior.get(m, {}).get(fld, float('nan')):.3g} | "
                     + " | ".join(f"{noise['per_pair'][nm][m][fld]:.3g}" for nm in names) + " |")
        if m in noise.get("final_loss", {}):
            L.append(f"| {SHORT[m]} | loss | - | " + " | ".join(
                f"{a:.3f} -> {b:.3f}" for a, b in zip(noise["initial_loss"][m], noise["final_loss"][m])) + " |")
    return L


def _discussion(s) -> str:
    var, rd, sim, paper = s["variants"], s["range_error"]["all"], s["simulation_table_i"], s["paper_rmse_real_flights"]
    rw, rst, dr = s["rmse"], s["rmse_steady"], s["dead_reckoning"]
    best, bst = s["ranking"][0], s["ranking_steady"][0]
    sec = s["ranking_steady"][1]
    ci_b, ci_s = s["rmse_steady_ci"][bst], s["rmse_steady_ci"][sec]
    has_ci = all(math.isfinite(v) for v in (*ci_b, *ci_s))
    overlap = has_ci and ci_b[1] >= ci_s[0] and ci_s[1] >= ci_b[0]
    T = ["## Discussion", "",
         f"* **Best.** Best whole run: **{LABELS[best]}** ({_f(rw[best])} m; order {_order(rw)}). Best steady: "
         f"**{LABELS[bst]}** ({_f(rst[bst])} m; order {_order(rst)}); the runner-up {LABELS[sec]} ({_f(rst[sec])} m) has "
         + (f"a 95 % CI that {'overlaps' if overlap else 'does not overlap'} the best's" if has_ci else "no CI")
         + f". Steady RMSEs span "
         f"{_f(min(rst.values()))}-{_f(max(rst.values()))} m, whole-run ones {_f(min(rw.values()))}-{_f(max(rw.values()))} m "
         "(before its start every method reports the same grid posterior, so the whole run differs less). Best steady "
         "per pair: " + ", ".join(f"{nm} {SHORT[p['ranking_steady'][0]]}" for nm, p in s["pairs"].items()) + "."]
    sig = [(a, b, st) for a, b, _, st in _paired_rows(s["paired"]) if st is not None and (st["ci"][0] > 0 or st["ci"][1] < 0)]
    T.append("* **Paired differences (steady).** " + ("CIs excluding 0: " + "; ".join(
        f"{SHORT.get(a, a)} - {SHORT.get(b, b)} {st['mean']:+.3f} m" for a, b, st in sig) if sig
        else "No paired steady difference has a CI excluding 0") + f" (over {s['seeds']} seeds).")
    pm = [m for m in METHODS if m in sim["rmse_steady"]]
    real_order = sorted(pm, key=lambda m: rst[m])
    same = real_order == list(sim["ranking_steady"])
    T.append(f"* **Against the simulation.** Among the paper's four filters the real steady order is "
             f"{_order(rst, pm)}; the simulation's is {_order(sim['rmse_steady'], pm)} "
             f"({'the same' if same else 'a different order'}). Real steady {_f(min(rst[m] for m in pm))}-"
             f"{_f(max(rst[m] for m in pm))} m against simulated {_f(min(sim['rmse_steady'].values()))}-"
             f"{_f(max(sim['rmse_steady'].values()))} m. The paper's real-flight order is {_order(paper, list(paper))}; "
             f"here {_order(rw, list(paper))} (whole run), {_order(rst, list(paper))} (steady).")
    ratio = {m: rst[m] / dr["steady"] for m in METHODS}
    above = [m for m in METHODS if rst[m] > dr["steady"]]
    T.append(f"* **Dead reckoning** (VIO only from x_hat_0 = 0): {_f(dr['whole'])} m whole, {_f(dr['steady'])} m steady. "
             "Steady RMSE / dead reckoning: " + ", ".join(f"{SHORT[m]} {ratio[m]:.2f}" for m in METHODS) + ". "
             + (f"Above dead reckoning: {', '.join(SHORT[m] for m in above)}." if above
                else "Every filter is below dead reckoning."))
    po = s["posterior_only"]["steady"]
    beat = [m for m in METHODS if rst[m] < po]
    T.append(f"* **The grid posterior alone** (moved by the VIO, never a filter) has {_f(po)} m steady; "
             + (f"below it: {', '.join(SHORT[m] for m in beat)}" if beat else "no filter is below it")
             + (f"; not below it: {', '.join(SHORT[m] for m in METHODS if m not in beat)}." if len(beat) < len(METHODS)
                else "."))
    late = [nm for nm, p in s["pairs"].items() if math.isfinite(p["start_s"]) and p["start_s"] > s["burn_in_s"]]
    never = [nm for nm, p in s["pairs"].items() if p["started_share"] < 1]
    T.append("* **Start.** The filters start (median over seeds) " + ", ".join(
        f"{nm} {_f(p['start_s'], 1)} s" for nm, p in s["pairs"].items()) + " after the pair's first range"
        + (f"; in {', '.join(late)} after the steady boundary, so its steady RMSE includes posterior-only time" if late
           else "") + (f"; not started in every seed: {', '.join(never)}" if never else "") + ".")
    eff = []
    if "paper_start" in var:
        eff.append(f"**initialisation** (paper_start, x_hat_0 = 0, minus headline): {_delta(var['paper_start'], s)}")
    if "prior_noise" in var:
        eff.append("**noise fit** (prior_noise minus headline): " + (
            _delta(var["prior_noise"], s) if s["design"]["noise"].startswith("fitted")
            else f"not measured here (the headline noise is already '{s['design']['noise']}')"))
    if "no_robust" in var:
        eff.append(f"**Huber weight** (no_robust minus headline): {_delta(var['no_robust'], s)}")
    if "lever_ignored" in var:
        eff.append(f"**lever arms** (lever_ignored minus headline): {_delta(var['lever_ignored'], s)}")
    if eff:
        T.append("* **What each design choice is worth** (steady RMSE; positive: the choice helps): "
                 + "; ".join(eff) + ".")
    other = [vn for vn in var if vn not in ("real", "paper_start", "prior_noise", "no_robust", "lever_ignored")]
    if other:
        T.append("* **Other variants** (steady; best method): " + "; ".join(
            f"{vn} {_f(min(var[vn]['rmse_steady'].values()))}-{_f(max(var[vn]['rmse_steady'].values()))} m, best "
            f"{SHORT[var[vn]['ranking_steady'][0]]}" for vn in other) + f" (headline {_f(min(rst.values()))}-"
            f"{_f(max(rst.values()))} m, best {SHORT[bst]}).")
    an = s["anees"]
    over = [m for m in METHODS if an[m] > 2]
    close = min(METHODS, key=lambda m: abs(math.log(an[m] / 2)))
    T.append("* **Consistency** (ANEES steady, 2 if the covariance is right): " + ", ".join(
        f"{SHORT[m]} {an[m]:.3g}" for m in METHODS) + f"; closest to 2: {SHORT[close]}; "
        + (f"above 2 (errors larger than claimed): {', '.join(SHORT[m] for m in over)}." if over
           else "none above 2.") + " No chi-square band is drawn: the 10 Hz NEES samples of one run are correlated "
        "and the seeds share the range errors.")
    T.append(f"* **The ranges** (pooled): mean error {rd['mean']:+.3f} m, robust sigma {rd['robust_sigma']:.3f} m, "
             f"skewness {rd['skewness']:.2f}, {100 * rd['outlier_share']:.1f} % beyond 0.5 m "
             f"({100 * rd['outlier_share_positive']:.1f} % positive), a range every {rd['median_interval_s']:.2f} s "
             f"(median; at most {rd['max_interval_s']:.1f} s), up to {rd['event_displacement_max_m']:.1f} m of relative "
             "motion between two ranges.")
    T.append(f"* **Caveats.** One flight ({len(s['pairs'])} pairs, {rd['n']} ranges): the CIs cover only the "
             "simulated VIO noise, not the range errors, which are one realisation; the per-pair rankings show how "
             "much one flight decides. The VIO is simulated from motion capture (no real VIO in the sample), the "
             "height difference is known, and the lever-arm attitudes come from motion capture.")
    return "\n".join(T)
