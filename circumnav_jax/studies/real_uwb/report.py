"""Figures (PNG) and the Markdown report of the real-uwb study."""

from __future__ import annotations

import os

import numpy as np

from circumnav_jax.studies.output import pyplot, save
from circumnav_jax.studies.real_uwb.setup import LABELS, METHODS

COLORS = {"rls": "tab:orange", "kf": "tab:blue", "modified_kf": "tab:green", "bias_compensated_kf": "tab:red"}
SHORT = {"rls": "RLS", "kf": "KF", "modified_kf": "mod. KF", "bias_compensated_kf": "bias-comp. KF"}


def write_figures(out_dir, first, names, arrays, grid_t, s) -> list[str]:
    """first: the headline run's per-step outputs for the first chunk of seeds
    ({method: {"err_t": (S, P, M), "p_hat": (S, P, M, 2)}})."""
    plt = pyplot()
    files = []
    p = 0  # the first pair (ifo001-ifo002)
    gv = arrays.grid_valid[p]
    ev = arrays.ev_valid[p]

    # estimated vs true relative trajectory (seed 0): whole run, and the steady part
    fig, axes = plt.subplots(1, 2, figsize=(12, 6))
    for ax, part in zip(axes, ("whole run", "steady")):
        g = gv if part == "whole run" else arrays.grid_steady[p]
        e = ev if part == "whole run" else arrays.ev_steady[p]
        truth = arrays.grid_p_true[p][g]
        ax.plot(truth[:, 0], truth[:, 1], "k-", lw=2, label="motion capture")
        ax.plot(arrays.ev_p_true[p][e][:, 0], arrays.ev_p_true[p][e][:, 1], "ko", ms=3, label="at range events")
        for m in METHODS:
            ph = first[m]["p_hat"][0, p][g]
            ax.plot(ph[:, 0], ph[:, 1], color=COLORS[m], lw=0.9, alpha=0.85, label=LABELS[m])
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title(f"{part}" + ("" if part == "whole run" else f" (from {s['burn_in_s']:.0f} s after the first range)"),
                     fontsize=9)
    axes[0].legend(fontsize=8, loc="best")
    fig.suptitle(f"{names[p]}: relative position $p_{{ij}} = p_i - p_j$ from real ranges (VIO seed 0)", fontsize=10)
    files.append(save(fig, out_dir, f"xy_estimates_{names[p]}.png", dpi=110))

    # error over time per method, every pair
    fig, axes = plt.subplots(len(names), 1, figsize=(9, 2.8 * len(names)), sharex=True, squeeze=False)
    for q, nm in enumerate(names):
        ax = axes[q, 0]
        g = arrays.grid_valid[q]
        t = grid_t[q][g]
        for m in METHODS:
            e = first[m]["err_t"][:, q][:, g]
            ax.plot(t, e.mean(0), color=COLORS[m], lw=1, label=LABELS[m])
            if e.shape[0] > 1:
                lo, hi = np.percentile(e, [5, 95], axis=0)
                ax.fill_between(t, lo, hi, color=COLORS[m], alpha=0.15)
        te = arrays.ev_t[q][arrays.ev_valid[q]]
        ax.plot(te, np.full_like(te, 0.02), "k|", ms=8, label="range events")
        ax.axvline(te[0] + s["burn_in_s"], color="gray", ls="--", lw=1)
        ax.set_yscale("log")
        ax.set_ylabel("$\\|\\hat p_{ij} - p_{ij}\\|$ (m)")
        ax.set_title(nm, fontsize=9)
        if q == 0:
            ax.legend(fontsize=7, ncol=3, loc="upper right")
    axes[-1, 0].set_xlabel("time (s)")
    n_seeds = first["kf"]["err_t"].shape[0]
    fig.suptitle(f"Error vs time, real ranges (mean, 5-95 % band over {n_seeds} VIO seeds; dashed: steady from)",
                 fontsize=10)
    files.append(save(fig, out_dir, "error_vs_time.png", dpi=110))

    # range error histogram
    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    errs = [arrays.ev_d[q][arrays.ev_valid[q]] - arrays.ev_gt[q][arrays.ev_valid[q]] for q in range(len(names))]
    bins = np.linspace(-0.6, 1.0, 33)
    ax.hist(errs, bins=bins, stacked=True, label=names, alpha=0.8)
    allr = s["range_error"]["all"]
    x = np.linspace(-0.6, 1.0, 300)
    n = sum(len(e) for e in errs)
    pdf = np.exp(-0.5 * ((x - allr["median"]) / allr["robust_sigma"]) ** 2) / (allr["robust_sigma"] * np.sqrt(2 * np.pi))
    ax.plot(x, pdf * n * (bins[1] - bins[0]), "k--", lw=1.2,
            label=f"Gaussian, robust sigma {allr['robust_sigma']:.3f} m")
    ax.axvline(0.5, color="gray", ls=":", lw=1)
    ax.axvline(-0.5, color="gray", ls=":", lw=1)
    ax.set_xlabel("range - gt_range (m)")
    ax.set_ylabel("events")
    ax.set_title(f"Real drone-to-drone UWB range error ({n} events; mean {allr['mean']:+.3f}, std {allr['std']:.3f}, "
                 f"skew {allr['skewness']:.2f})", fontsize=9)
    ax.legend(fontsize=8)
    files.append(save(fig, out_dir, "range_error_hist.png", dpi=120))

    # RMSE: real data beside the simulation and the paper
    fig, ax = plt.subplots(figsize=(8.5, 4.5))
    groups = [("real, whole run", "rmse", "rmse_ci"), ("real, steady", "rmse_steady", "rmse_steady_ci")]
    width = 0.2
    xs = np.arange(len(METHODS))
    for gi, (lab, k, kci) in enumerate(groups):
        vals = np.array([s[k][m] for m in METHODS])
        ci = np.array([s[kci][m] for m in METHODS])
        ax.bar(xs + (gi - 1.5) * width, vals, width, yerr=[vals - ci[:, 0], ci[:, 1] - vals], label=lab,
               color=["tab:purple", "tab:pink"][gi])
    sim = s["simulation_table_i"]
    ax.bar(xs + 0.5 * width, [sim["rmse"][m] for m in METHODS], width, label="simulation, whole run", color="tab:gray")
    ax.bar(xs + 1.5 * width, [sim["rmse_steady"][m] for m in METHODS], width, label="simulation, steady",
           color="silver")
    paper = s["paper_rmse_real_flights"]
    with_paper = [i for i, m in enumerate(METHODS) if m in paper]
    ax.plot(xs[with_paper], [paper[METHODS[i]] for i in with_paper], "k*", ms=10, ls="none",
            label="paper (real flights)")
    ax.set_xticks(xs)
    ax.set_xticklabels([SHORT[m] for m in METHODS])
    ax.set_ylabel("RMSE (m), 95 % CI over VIO seeds")
    ax.set_title("Table I: real MILUV ranges (pooled over pairs) vs simulation vs paper", fontsize=10)
    ax.legend(fontsize=8)
    files.append(save(fig, out_dir, "rmse_vs_simulation.png", dpi=120))

    # variants
    var = s["variants"]
    fig, ax = plt.subplots(figsize=(10, 4.5))
    vn = list(var)
    width = 0.2
    for i, m in enumerate(METHODS):
        vals = np.array([var[v]["rmse_steady"][m] for v in vn])
        ci = np.array([var[v]["rmse_steady_ci"][m] for v in vn])
        ax.bar(np.arange(len(vn)) + (i - 1.5) * width, vals, width, yerr=[vals - ci[:, 0], ci[:, 1] - vals],
               color=COLORS[m], label=LABELS[m])
    ax.set_xticks(np.arange(len(vn)))
    ax.set_xticklabels([v.replace("_", "\n") for v in vn], fontsize=8)
    ax.set_yscale("log")
    ax.set_ylabel("steady RMSE (m), pooled over pairs")
    ax.set_title("What changes the ranking: variants of the real-data run", fontsize=10)
    ax.legend(fontsize=8)
    files.append(save(fig, out_dir, "variants_rmse.png", dpi=120))
    return files


def _f(v, nd=2):
    return f"{v:.{nd}f}"


def _ci(d, k, m, nd=2):
    return f"{_f(d[k][m], nd)} [{_f(d[k + '_ci'][m][0], nd)}, {_f(d[k + '_ci'][m][1], nd)}]"


def write_report(out_dir, s) -> str:
    names = list(s["pairs"])
    rs = s["range_error"]
    sim = s["simulation_table_i"]
    paper = s["paper_rmse_real_flights"]
    lines = [
        "# Relative localization on real UWB ranges (MILUV sample)",
        "",
        f"Experiment `{s['experiment']}` from `{s['data_dir']}`; {s['seeds']} VIO-noise seeds (seed {s['seed']}), "
        f"{s['dtype']}; wall time {s['seconds']:.1f} s (compile included). Steady = from {s['burn_in_s']:.0f} s after a "
        "pair's first range. Intervals are 95 % over VIO-noise seeds only: the range errors are one real "
        "realisation (one flight), so they do not cover it; the three pairs are three realisations.",
        "",
        "## The real ranges",
        "",
        "| pair | events | rate (Hz) | median / max gap (s) | median / max displacement between ranges (m) | "
        "error mean (m) | std | robust sigma | skewness | share abs(error) > 0.5 m | beyond 3 robust sigma | "
        "tag height difference (m) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for nm in names + ["all"]:
        r = rs[nm]
        disp = (f"{r['event_displacement_median_m']:.2f} / {r['event_displacement_max_m']:.2f}"
                if "event_displacement_median_m" in r else "-")
        hh = r.get("relative_height_range_m")
        lines.append(
            f"| {nm} | {r['n']} | {r['rate_hz']:.2f} | {r['median_interval_s']:.2f} / {r['max_interval_s']:.2f} | {disp} "
            f"| {r['mean']:+.3f} | {r['std']:.3f} | {r['robust_sigma']:.3f} | {r['skewness']:.2f} | "
            f"{100 * r['outlier_share']:.1f} % | {100 * r['beyond_3_robust_sigma_share']:.1f} % | "
            + (f"{hh[0]:+.2f} .. {hh[1]:+.2f}" if hh else "-") + " |")
    fp = s["fixed_period_usable_updates"]
    lines += [
        "",
        "Error = calibrated `range` - `gt_range` (3-D, tag to tag). Planar errors after removing the known height are "
        f"nearly the same (pooled mean {rs['all']['planar_mean']:+.3f} m, robust sigma {rs['all']['planar_robust_sigma']:.3f} m). "
        f"The drones take off at about {s.get('takeoff_s', float('nan')):.0f} s; before that the relative displacement is "
        "VIO noise only.",
        "",
        "A fixed 0.1 s filter period with NaN where no range arrived would leave the filters these updates "
        "(a step updates only when its range and the previous step's both exist): "
        + "; ".join(f"{nm} {fp[nm]['usable_updates']} of {fp[nm]['event_driven_updates']}" for nm in names)
        + ". Hence the event-driven period used here (one step per range event).",
        "",
        "## Design",
        "",
        "- **Filter period**: one filter step per range event of the pair, dt_k = t_k - t_{k-1} (traced, so one "
        "compiled step serves every interval). The per-0.1 s Q, Sigma*_1,2 and Sigma_delta of the simulation "
        "study are scaled by dt_k / 0.1 s; Sigma*_0, a and the RLS forgetting factor count events; u_ij = 0. "
        "Algorithm 1 is not applied (its gate and EWM assume 200 Hz samples).",
        "- **Ranges and lever arms**: the calibrated range between tag a on i and tag b on j, made planar with the "
        "known tag height difference (motion capture + tags.yaml); the planar tag-to-tag vector is p_ij + l_k, "
        "l_k = (C_i a - C_j b)_xy. Each step converts it to a centre range along the filter's own prior direction "
        "(r = -u'l + sqrt(rho^2 - ||l||^2 + (u'l)^2)).",
        "- **VIO**: motion capture + a Brownian VIO error per drone, std "
        f"{s['design']['vio'].split('std ')[1]}; optional velocity bias (variant).",
        "- **Metric**: every 0.1 s, the last posterior moved by the relative VIO since (what a drone flies on), "
        "against motion capture; pooled RMSE = sqrt of the mean over pairs of the per-pair MSE.",
        "",
        "## Table I side by side",
        "",
        "| method | paper (real flights) | simulation, whole run | simulation, steady | **real UWB, whole run** | "
        "**real UWB, steady** | radial bias steady (m) | ANEES at ranges |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for m in METHODS:
        lines.append(
            f"| {LABELS[m]} | {_f(paper[m]) if m in paper else '-'} | {_f(sim['rmse'][m])} | {_f(sim['rmse_steady'][m])} "
            f"| {_ci(s, 'rmse', m)} | {_ci(s, 'rmse_steady', m)} | {s['radial_bias_steady'][m]:+.2f} | {s['anees'][m]:.3g} |")
    lines += [
        f"| dead-reckoned VIO, no range (xhat_0 = 0) | - | - | - | {_f(s['vio_only_rmse'])} | "
        f"{_f(s['vio_only_rmse_steady'])} | - | - |",
        "",
        f"Simulation numbers: {sim['source']} (nothing re-run).",
        "",
        "| ranking (best first) | whole run | steady |",
        "|---|---|---|",
        f"| paper (real flights) | {' < '.join(sorted(paper, key=paper.get))} | - |",
        f"| simulation | {' < '.join(sim['ranking'])} | {' < '.join(sim['ranking_steady'])} |",
        f"| **real UWB, pooled** | {' < '.join(s['ranking'])} | {' < '.join(s['ranking_steady'])} |",
    ]
    for nm in names:
        lines.append(f"| real UWB, {nm} | {' < '.join(s['pairs'][nm]['ranking'])} | "
                     f"{' < '.join(s['pairs'][nm]['ranking_steady'])} |")
    lines += ["", "## Per pair (real ranges)", "",
              "| method | " + " | ".join(f"{nm} whole | {nm} steady" for nm in names) + " |",
              "|---|" + "---|" * (2 * len(names))]
    for m in METHODS + ("vio_only",):
        row = []
        for nm in names:
            d = s["pairs"][nm][m]
            row.append(f"{_f(d['rmse'])} [{_f(d['rmse_ci'][0])}, {_f(d['rmse_ci'][1])}]")
            row.append(f"{_f(d['rmse_steady'])} [{_f(d['rmse_steady_ci'][0])}, {_f(d['rmse_steady_ci'][1])}]")
        lines.append(f"| {LABELS.get(m, 'dead-reckoned VIO only')} | " + " | ".join(row) + " |")
    lines += ["", "Paired differences over seeds (pooled RMSE, method minus modified KF):", "",
              "| difference | mean | 95 % CI | p |", "|---|---|---|---|"]
    for k, v in s["paired"].items():
        lines.append(f"| {k} | {v['mean']:+.3f} | [{v['ci'][0]:+.3f}, {v['ci'][1]:+.3f}] | {v['p_value']:.2g} |")
    var = s["variants"]
    lines += ["", "## Variants (same VIO draws; pooled over pairs)", "",
              "| variant | " + " | ".join(f"{SHORT[m]} whole / steady" for m in METHODS)
              + " | centre-range RMS error (m), RLS / KF | ranking steady |",
              "|---|" + "---|" * (len(METHODS) + 2)]
    for vn, v in var.items():
        cells = [f"{_f(v['rmse'][m])} / {_f(v['rmse_steady'][m])}" for m in METHODS]
        cr = v["centre_range_err_rms"]
        lines.append(f"| **{vn}**: {v['description']} | " + " | ".join(cells)
                     + f" | {cr['rls']:.3f} / {cr['kf']:.3f} | {' < '.join(v['ranking_steady'])} |")
    lines += ["", _discussion(s), "", "## Figures", ""]
    for f in s.get("figures", []):
        lines.append(f"![{f}]({f})")
    lines += ["", f"Reproduce: `circumnav study real-uwb --trials {s['seeds']} --seed {s['seed']} --out DIR` "
              f"(data folder: `$CIRCUMNAV_MILUV_DIR`, default the packaged copy `circumnav_jax/data/miluv`).", ""]
    path = os.path.join(out_dir, "report.md")
    with open(path, "w") as f:
        f.write("\n".join(lines))
    return path


def _order(d: dict) -> str:
    return " < ".join(SHORT[m] for m in sorted(METHODS, key=lambda m: d[m]))


def _discussion(s) -> str:
    sim, var, rd = s["simulation_table_i"], s["variants"], s["range_error"]["all"]
    best, best_steady = s["ranking"][0], s["ranking_steady"][0]
    worse_whole = [m for m in METHODS if s["rmse"][m] > s["vio_only_rmse"]]
    worse_steady = [m for m in METHODS if s["rmse_steady"][m] > s["vio_only_rmse_steady"]]
    pd_, gr, dn = var.get("perfect_data"), var.get("gaussian_ranges"), var.get("dense_gaussian_ranges")
    li, lt = var.get("lever_ignored"), var.get("lever_true_direction")
    same_steady = s["ranking_steady"] == sim["ranking_steady"]
    per_pair = {nm: s["pairs"][nm]["ranking_steady"][0] for nm in s["pairs"]}
    kfs = [m for m in METHODS if m != "rls"]
    t = [
        "## Discussion",
        "",
        f"* **Ranking as measured.** Pooled over the three pairs, the best method over the whole run is "
        f"**{LABELS[best]}** ({_order(s['rmse'])}) and in the steady part **{LABELS[best_steady]}** "
        f"({_order(s['rmse_steady'])}). The simulation's steady order is {_order(sim['rmse_steady'])}; the real data "
        + ("give the same order, for a different reason and with gaps of another size" if same_steady
           else "change it, and the gaps are of another size")
        + f": steady {_f(min(s['rmse_steady'].values()))}-{_f(max(s['rmse_steady'].values()))} m here against "
        f"{_f(min(sim['rmse_steady'].values()))}-{_f(max(sim['rmse_steady'].values()))} m in simulation. Best steady "
        "method per pair: " + ", ".join(f"{nm} {SHORT[m]}" for nm, m in per_pair.items())
        + ". The paper's real flights had the modified KF best and RLS worst; these data do not reproduce that.",
        "* **Worse than no ranges.** Dead-reckoned VIO from xhat_0 = 0 without any range has "
        f"{_f(s['vio_only_rmse'])} m whole run, {_f(s['vio_only_rmse_steady'])} m steady (it keeps the initial error, "
        "the distance at the first range). "
        + (f"Over the whole run {', '.join(SHORT[m] for m in worse_whole)} are above it; " if worse_whole else
           "Over the whole run every method is below it; ")
        + (f"in the steady part {', '.join(SHORT[m] for m in worse_steady)} still are: on these data the range "
           "updates move those filters away from the truth." if worse_steady else
           "in the steady part every method is below it."),
    ]
    t.append(
        f"* **Sparsity is what separates the methods.** A pair gets a range every {rd['median_interval_s']:.1f} s "
        f"(median; up to {rd['max_interval_s']:.1f} s), {rd['rate_hz']:.2f} Hz instead of the simulation's 10 Hz after "
        "Algorithm 1, and between two ranges the relative position moves by up to "
        f"{rd['event_displacement_max_m']:.1f} m. Two approximations of the KFs that cost nothing at 0.1 s "
        "(|delta| about 0.08 m on the simulated circle) then dominate: (i) the paper's "
        "y = (d_k^2 - d_{k-1}^2 - ||delta||^2)/2 equals p_{k-1}'delta but is used as H x_k = p_k'delta, an offset of "
        "||delta||^2 (square metres here); (ii) the constant-velocity prediction p_k = p_{k-1} + dt v_{k-1} credits a "
        "velocity change within the interval to the position only in part. The bias-compensated KF uses the "
        "consistent index (ytilde = p_k'delta) and removes (i), not (ii), and is the best KF; RLS carries the position "
        "as theta + sum(delta), so neither applies to it, and a large displacement is a well-conditioned regressor "
        "for it (its error falls at the multi-metre displacements; the first over 2 m comes at "
        + ", ".join(f"{s['range_error'][nm]['first_displacement_over_2m_s']:.0f} s" for nm in s["pairs"])
        + " in the three pairs, see the error figure)."
        + (f" The **perfect_data** variant (gt ranges, no VIO noise, true lever direction) isolates this model error: "
           f"RLS reaches {_f(pd_['rmse_steady']['rls'], 3)} m steady, the KFs stay at "
           f"{_f(min(pd_['rmse_steady'][m] for m in kfs))}-{_f(max(pd_['rmse_steady'][m] for m in kfs))} m." if pd_
           else ""))
    if dn:
        t.append(
            f"* With a synthetic range every 0.1 s on the same real trajectories (**dense_gaussian_ranges**, Gaussian "
            f"noise of the real robust sigma), the KFs drop to {_f(min(dn['rmse_steady'][m] for m in kfs))}-"
            f"{_f(max(dn['rmse_steady'][m] for m in kfs))} m steady (RLS {_f(dn['rmse_steady']['rls'])} m; order "
            f"{_order(dn['rmse_steady'])}): their failure above is the event rate, not the trajectories. What remains "
            "above the simulation's 0.2-0.45 m is the flight (obstacle-avoiding manoeuvres instead of a slow circle) "
            "and the raw 0.1 m range noise at 10 Hz (no Algorithm 1 smoothing of 200 Hz samples); the simulation's "
            "advantage of the bias-compensated KF does not carry over"
            + (" (it is last here)." if dn["ranking_steady"][-1] == "bias_compensated_kf" else "."))
    if gr:
        diffs = {m: gr["rmse_steady"][m] - s["rmse_steady"][m] for m in METHODS}
        pos = rd["outlier_share_positive"] == rd["outlier_share"]
        t.append(
            f"* **Outliers** (real errors: mean {rd['mean']:+.3f} m, std {rd['std']:.3f} m against a robust sigma of "
            f"{rd['robust_sigma']:.3f} m, skewness {rd['skewness']:.2f}, {100 * rd['outlier_share']:.1f} % beyond 0.5 m"
            + (", all positive: NLOS-like" if pos else "") + ") matter much less than sparsity here. Replacing the real "
            "errors by Gaussian ones of the same robust sigma at the same times (**gaussian_ranges**) changes the "
            "steady RMSE by " + ", ".join(f"{SHORT[m]} {diffs[m]:+.2f} m" for m in METHODS)
            + f" and gives the order {_order(gr['rmse_steady'])}"
            + (" (the same as with the real errors)." if gr["ranking_steady"] == s["ranking_steady"]
               else f" (real errors: {_order(s['rmse_steady'])}).")
            + " No method has an outlier gate: Algorithm 1's gate needs dense samples, and the filters take every "
            "range.")
    if li and lt:
        cr = var["real"]["centre_range_err_rms"]
        t.append(
            "* **Lever arms** (tags up to 0.45 m apart in the plane, more than the range noise): the centre range "
            f"from the planar tag range has an RMS error of {li['centre_range_err_rms']['kf']:.3f} m when the arms are "
            f"ignored, {lt['centre_range_err_rms']['kf']:.3f} m along the true direction (what is left is the range error "
            f"itself), and along each filter's own direction RLS {cr['rls']:.3f}, KF {cr['kf']:.3f}, modified KF "
            f"{cr['modified_kf']:.3f}, bias-compensated KF {cr['bias_compensated_kf']:.3f} m: the correction helps a filter "
            "only as far as its direction is right. Steady RMSE with arms ignored / own direction / true direction: "
            + ", ".join(f"{SHORT[m]} {_f(li['rmse_steady'][m])} / {_f(s['rmse_steady'][m])} / {_f(lt['rmse_steady'][m])}"
                        for m in METHODS) + ".")
    if "unscaled_params" in var:
        u = var["unscaled_params"]
        t.append("* Scaling Q, Sigma*_1,2 and Sigma_delta with the interval is not what breaks the KFs: the per-0.1 s "
                 "values used per event unscaled give steady " + ", ".join(f"{SHORT[m]} {_f(u['rmse_steady'][m])}"
                                                                         for m in METHODS) + " m.")
    if "vio_bias" in var:
        v = var["vio_bias"]
        t.append("* A VIO velocity bias of 0.02 m/s per drone and axis gives steady "
                 + ", ".join(f"{SHORT[m]} {_f(v['rmse_steady'][m])}" for m in METHODS)
                 + " m: RLS, which accumulates delta into its position, is the one that drifts.")
    t.append(
        "* **Consistency.** ANEES at the range events (2 if consistent): "
        + ", ".join(f"{SHORT[m]} {s['anees'][m]:.3g}" for m in METHODS)
        + ". Every filter is overconfident on these data; the paper's Sigma* = diag(0.025, 0.002, 0.002) describes "
        "10 Hz smoothed ranges, not single raw ranges seconds apart.")
    t.append(
        f"* **Whole run vs steady.** The drones take off at about {s.get('takeoff_s', float('nan')):.0f} s; until the "
        "first large displacements delta is small (VIO noise only while on the ground), the range differences carry "
        "little information, RLS divides range noise by that small regressor (whole run "
        f"{_f(s['rmse']['rls'])} m against {_f(s['rmse_steady']['rls'])} m steady) and the KFs keep their prior "
        "xhat_0 = 0.")
    t.append(
        "* **Caveats.** One flight of about 75 s and 40 ranges per pair: the CIs cover only the simulated VIO noise, "
        "and the per-pair rankings show how much one flight decides. The VIO is simulated from motion capture (no "
        "real VIO in the sample), the height is taken as known, and the attitudes for the lever arms come from "
        "motion capture (a drone has its own and would receive its neighbour's with its VIO).")
    return "\n".join(t)
