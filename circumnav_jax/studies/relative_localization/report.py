"""Figures (matplotlib Figures, saved as PNG) and the Markdown report of the relative-localization study.

:func:`figures` draws the per-trial curves (what :func:`write_figures` saves), :func:`summary_figures`
the per-method bars from the JSON summary alone.
"""

from __future__ import annotations

import os

import numpy as np

from circumnav_jax.experiment import metrics
from circumnav_jax.studies.output import figure, save_all
from circumnav_jax.studies.relative_localization.setup import HYPOTHESIS_SHORT, LABELS, METHODS, PAPER_RMSE, SENSITIVITY

__all__ = ["figures", "summary_figures", "write_figures", "write_report"]

COLORS = {"rls": "tab:orange", "kf": "tab:blue", "modified_kf": "tab:green", "bias_compensated_kf": "tab:red"}
ORDER = ("kf", "modified_kf", "bias_compensated_kf", "rls")  # the methods, KFs first (the summary bars)


def write_figures(out_dir, res, example, scenario, anees_bounds, hyp) -> list[str]:
    """Save :func:`figures` as PNGs in ``out_dir``; returns their names."""
    return save_all(figures(res, example, scenario, anees_bounds, hyp), out_dir)


def figures(res, example, scenario, anees_bounds, hyp) -> dict:
    """The study's figures, ``{PNG name: Figure}``: Fig. 5(a) xy estimates of trial 0, Fig. 5(b) error
    vs time, radial bias vs time, ANEES vs time, steady RMSE under the hypotheses.

    res: per method the per-trial arrays of :func:`run_trials`; example: trial 0's ``truth`` and
    per-method ``p_hat_t``; anees_bounds: the per-instant chi-square bounds; hyp: the summary's
    ``hypotheses``."""
    out = {}
    t = (np.arange(res["kf"]["err_t"].shape[1]) + 1) * scenario.record_every * scenario.dt

    # Fig. 5(a): xy estimates vs truth (trial 0)
    fig, ax = figure((6, 6), dpi=120)
    ax.plot(example["truth"][:, 0], example["truth"][:, 1], "k-", lw=2, label="ground truth")
    for m in METHODS:
        ax.plot(example[m][:, 0], example[m][:, 1], color=COLORS[m], lw=0.8, alpha=0.8, label=LABELS[m])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("Fig. 5(a) in simulation: relative position estimates $\\hat p_{12}$ (trial 0)")
    ax.legend(loc="upper right", fontsize=8)
    out["fig5a_xy_estimates.png"] = fig

    # Fig. 5(b): error vs time, mean and 5-95 % band over trials
    fig, ax = figure((8, 4.5), dpi=120)
    for m in METHODS:
        e = res[m]["err_t"]
        ax.plot(t, e.mean(0), color=COLORS[m], label=LABELS[m])
        lo, hi = np.percentile(e, [5, 95], axis=0)
        ax.fill_between(t, lo, hi, color=COLORS[m], alpha=0.15)
    ax.axvline(scenario.burn_in_s, color="gray", ls="--", lw=1)
    ax.text(scenario.burn_in_s, ax.get_ylim()[1] * 0.95, " burn-in", color="gray", va="top", fontsize=8)
    ax.set_yscale("log")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("$e_{12,k} = \\|\\hat p_{12} - p_{12}\\|$ (m)")
    ax.set_title(f"Fig. 5(b) in simulation: error vs time (mean, 5-95 % band over {e.shape[0]} trials)")
    ax.legend(fontsize=8)
    out["fig5b_error_vs_time.png"] = fig

    # radial error: the "inside the ground-truth circle" bias
    fig, ax = figure((8, 4.5), dpi=120)
    for m in METHODS:
        r = res[m]["rad_t"]
        mean = r.mean(0)
        se = r.std(0, ddof=1) / np.sqrt(r.shape[0])
        ax.plot(t, mean, color=COLORS[m], label=LABELS[m])
        ax.fill_between(t, mean - 1.96 * se, mean + 1.96 * se, color=COLORS[m], alpha=0.25)
    ax.axhline(0, color="k", lw=0.8)
    ax.axvline(scenario.burn_in_s, color="gray", ls="--", lw=1)
    ax.set_ylim(-1.5, 0.5)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("$\\|\\hat p_{12}\\| - \\|p_{12}\\|$ (m)")
    ax.set_title("Radial bias vs time (mean and 95 % CI of the mean)")
    ax.legend(fontsize=8)
    out["radial_bias_vs_time.png"] = fig

    # ANEES vs time with chi-square bounds
    fig, ax = figure((8, 4.5), dpi=120)
    for m in METHODS:
        ax.plot(t, res[m]["nees_t"].mean(0), color=COLORS[m], label=LABELS[m])
    ax.axhspan(anees_bounds[0], anees_bounds[1], color="gray", alpha=0.3, label="95 % bounds per instant, chi2(2M)/M")
    ax.set_yscale("log")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("ANEES (position, 2 dof)")
    ax.set_title("Consistency: ANEES over trials vs time")
    ax.legend(fontsize=8)
    out["anees_vs_time.png"] = fig

    # hypotheses: steady RMSE per method and noise model
    fig, ax = figure((8, 4.5), dpi=120)
    groups = ["default"] + list(hyp)
    width = 0.2
    for i, m in enumerate(METHODS):
        vals, err = [], [[], []]
        for g in groups:
            if g == "default":
                v, lo, hi = metrics.rmse_ci(res[m]["mse_steady"])
            else:
                v = hyp[g]["rmse_steady"][m]
                lo, hi = hyp[g]["rmse_steady_ci"][m]
            vals.append(v)
            err[0].append(v - lo)
            err[1].append(hi - v)
        ax.bar(np.arange(len(groups)) + (i - 1.5) * width, vals, width, yerr=err, color=COLORS[m], label=LABELS[m])
    ax.set_xticks(np.arange(len(groups)))
    ax.set_xticklabels(["default noise"] + [HYPOTHESIS_SHORT.get(g, g) for g in groups[1:]], fontsize=8)
    ax.set_ylabel("steady RMSE (m), 95 % CI")
    ax.set_title("Ranking under the noise hypotheses")
    ax.legend(fontsize=8)
    out["hypotheses_rmse.png"] = fig
    return out


def summary_figures(s) -> dict:
    """From the JSON summary alone, ``{name: Figure}``: ``"methods"``, the whole-run and steady RMSE and
    radial bias per method (95 % CIs, the paper's real-flight RMSEs as stars); ``"hypotheses"``, the
    steady RMSE and radial bias of each method under the nominal noise and H1-H3."""
    d = s["methods_detail"]
    labels = [LABELS[m] for m in ORDER]
    x = np.arange(len(ORDER))
    fig, axes = figure((12, 4.2), 1, 2)
    for ax, key, title in ((axes[0], "rmse", "RMSE of $\\hat p_{12}$ (m)"),
                           (axes[1], "radial_bias", "radial bias $\\|\\hat p_{12}\\| - \\|p_{12}\\|$ (m)")):
        whole = np.array([d[m][key] for m in ORDER])
        steady = np.array([d[m][key + "_steady"] for m in ORDER])
        lohi = np.array([d[m][key + "_steady_ci"] for m in ORDER])
        ax.bar(x - 0.2, whole, 0.4, color="lightgray", label="whole run")
        ax.bar(x + 0.2, steady, 0.4, color="tab:blue", label=f"after {s['burn_in_s']:g} s burn-in")
        ax.errorbar(x + 0.2, steady, yerr=np.abs(lohi.T - steady), fmt="none", ecolor="k", capsize=4)
        ax.axhline(0, color="k", lw=0.8)
        ax.set_xticks(x, labels, rotation=15)
        ax.set_title(title)
    paper = [s["paper_rmse_real_flights"].get(m, np.nan) for m in ORDER]  # no paper number for ours
    axes[0].plot(x, paper, "r*", ms=12, label="paper (real flights)")
    for ax in axes:
        ax.legend(fontsize=8)
    fig.suptitle(f"Relative localization, {s['trials']} trials (95 % CIs)")
    out = {"methods": fig}

    cases = [("nominal", s["rmse_steady"], s["radial_bias_steady"])] + [
        (HYPOTHESIS_SHORT.get(h, h), v["rmse_steady"], v["radial_bias_steady"]) for h, v in s["hypotheses"].items()]
    fig, axes = figure((12, 4.2), 1, 2)
    w = 0.8 / len(cases)
    for i, (name, rmse, rad) in enumerate(cases):
        axes[0].bar(x + (i - (len(cases) - 1) / 2) * w, [rmse[m] for m in ORDER], w, label=name)
        axes[1].bar(x + (i - (len(cases) - 1) / 2) * w, [rad[m] for m in ORDER], w, label=name)
    for ax, title in zip(axes, ("steady RMSE (m)", "steady radial bias (m)")):
        ax.axhline(0, color="k", lw=0.8)
        ax.set_xticks(x, labels, rotation=15)
        ax.set_title(title)
    axes[0].legend(fontsize=8)
    out["hypotheses"] = fig
    return out



def _f(v, nd=3):
    return f"{v:.{nd}f}"


def _g(v):
    return f"{v:.3g}"


def _anees(dm) -> str:
    """'2.18 [2.12, 2.25] optimistic' from a methods_detail entry."""
    ci = dm["anees_steady_ci"]
    return f"{_g(dm['anees_steady'])} [{_g(ci[0])}, {_g(ci[1])}] {dm['anees_verdict']}"


def pooled_text(dm) -> str:
    """'2.18 [2.12, 2.25], above 2: optimistic' from a methods_detail entry."""
    ci, v = dm["anees_steady_ci"], dm["anees_verdict"]
    where = {"optimistic": "above 2: optimistic", "pessimistic": "below 2: pessimistic",
             "consistent": "contains 2: consistent"}.get(v, v)
    return f"{_g(dm['anees_steady'])} [{_g(ci[0])}, {_g(ci[1])}], {where}"


def _cov(c) -> str:
    """Per-instant coverage 'share (share above/below if it fails); 0.95 +- tolerance'."""
    if c["instants"] == 0:
        return "-"
    side = "" if c["ok"] else (f" ({c['above']:.2f} above)" if c["above"] >= c["below"] else f" ({c['below']:.2f} below)")
    return f"{c['coverage']:.2f}{side}; 0.95 +- {c['tolerance']:.2f}"


def write_report(out_dir, s, scenario) -> str:
    d = s["methods_detail"]
    lines = [
        "# Relative localization between quadrotors (paper Table I, Fig. 5) in simulation",
        "",
        f"{s['trials']} Monte-Carlo trials, seed {s['seed']}, {s['dtype']}, {scenario.n_steps * scenario.dt:.0f} s "
        f"at {1 / scenario.dt:.0f} Hz; steady = after {s['burn_in_s']:.0f} s (one revolution). "
        f"All methods see the same noise draws; intervals are 95 % over trials. Wall time {s['seconds']:.1f} s.",
        "",
        "## Table I side by side",
        "",
        "| method | paper RMSE (real flights, 10 trials) | RMSE whole run | RMSE steady | radial bias steady (m) "
        "| ANEES steady [95 % CI over trials] | per-instant coverage |",
        "|---|---|---|---|---|---|---|",
    ]
    for m in METHODS:
        paper = _f(PAPER_RMSE[m], 2) if m in PAPER_RMSE else "-"
        lines.append(
            f"| {LABELS[m]} | {paper} | {_f(d[m]['rmse'])} [{_f(d[m]['rmse_ci'][0])}, {_f(d[m]['rmse_ci'][1])}] "
            f"| {_f(d[m]['rmse_steady'])} [{_f(d[m]['rmse_steady_ci'][0])}, {_f(d[m]['rmse_steady_ci'][1])}] "
            f"| {_f(d[m]['radial_bias_steady'])} [{_f(d[m]['radial_bias_steady_ci'][0])}, {_f(d[m]['radial_bias_steady_ci'][1])}] "
            f"| {_anees(d[m])} | {_cov(d[m]['instant_coverage'])} |"
        )
    lo, hi = s["anees_bounds"]
    lines += [
        "",
        "Consistency (position NEES, 2 dof). The steady ANEES is time-pooled: the mean over trials of each trial's "
        "time-mean NEES after the burn-in, with a 95 % t interval over the independent trials (the steps of one "
        "trial are correlated, so chi-square bounds for trials x steps independent values would be far too narrow "
        "and are not used). Verdict: consistent if 2 lies inside the interval, optimistic if it lies above 2 (errors "
        "larger than the covariance says), pessimistic if below. Per instant, the NEES of the trials are independent: "
        f"two-sided 95 % bounds chi2(2 x {s['trials']})/{s['trials']} = [{lo:.3f}, {hi:.3f}] hold at each time step "
        "(the band of the ANEES-vs-time figure); the coverage is the share of the recorded steady instants inside "
        "them, expected 0.95 within the stated binomial tolerance (on an effective number of instants, since "
        "neighbouring instants are correlated), with the share above (optimistic) or below (pessimistic) where it "
        "fails.",
        "",
        "Verdicts (steady ANEES): " + "; ".join(f"{LABELS[m]} {pooled_text(d[m])}" for m in METHODS) + ".",
        "",
        f"Measured ranking (steady RMSE, best first): {', '.join(LABELS[m] for m in s['ranking_steady'])}.",
        "",
        "## Paired comparisons (steady, per-trial RMSE)",
        "",
        "| difference | mean | 95 % CI | p |",
        "|---|---|---|---|",
    ]
    for k, v in s["paired"].items():
        lines.append(f"| {k} | {v['mean']:+.4f} | [{v['ci'][0]:+.4f}, {v['ci'][1]:+.4f}] | {v['p_value']:.2g} |")
    lines += [
        "",
        f"The modified KF cuts the magnitude of the classical KF's steady radial bias by "
        f"{100 * s['radial_bias_cut_modified_vs_kf']:.0f} % ({_f(d['kf']['radial_bias_steady'])} m -> "
        f"{_f(d['modified_kf']['radial_bias_steady'])} m).",
        "",
        "Per-component steady bias (radial, tangential; mean [95 % CI], m):",
        "",
        "| method | radial | tangential |",
        "|---|---|---|",
    ]
    for m in METHODS:
        r, tg = d[m]["radial_component_bias_steady"], d[m]["tangential_component_bias_steady"]
        lines.append(f"| {LABELS[m]} | {r[0]:+.3f} [{r[1]:+.3f}, {r[2]:+.3f}] | {tg[0]:+.3f} [{tg[1]:+.3f}, {tg[2]:+.3f}] |")
    lines += [
        "",
        "## Sensitivity to Sigma_delta",
        "",
        "The paper's Sigma_delta = diag(0.002, 0.002) is ten times the relative displacement noise simulated here "
        "(2 x 0.01^2 = 2e-4 per axis). The modified KF uses it only to inflate R; the bias-compensated KF subtracts it, "
        "so it is run with the calibrated value. Both the other way round:",
        "",
        "| variant | RMSE steady | radial bias steady | ANEES steady [95 % CI over trials] | per-instant coverage |",
        "|---|---|---|---|---|",
    ]
    for k in SENSITIVITY:
        v = s["sensitivity"][k]
        lines.append(f"| {LABELS[k]} | {_f(v['rmse_steady'])} [{_f(v['rmse_steady_ci'][0])}, {_f(v['rmse_steady_ci'][1])}] "
                     f"| {_f(v['radial_bias_steady'])} | {_anees(d[k])} | {_cov(d[k]['instant_coverage'])} |")
    lines += ["", "## Why simulation and the paper's real flights differ: hypotheses tested", ""]
    lines.append("| noise model | " + " | ".join(LABELS[m] for m in METHODS) + " | ranking | RLS - modified KF (paired) |")
    lines.append("|---|" + "---|" * (len(METHODS) + 2))
    row = [f"{_f(d[m]['rmse_steady'])}" for m in METHODS]
    pr = s["paired"]["rls_minus_modified_kf_rmse_steady"]
    lines.append("| default (DESIGN.md) | " + " | ".join(row) + f" | {' < '.join(s['ranking_steady'])} | "
                 f"{pr['mean']:+.3f} [{pr['ci'][0]:+.3f}, {pr['ci'][1]:+.3f}] |")
    for h, v in s["hypotheses"].items():
        row = [f"{_f(v['rmse_steady'][m])}" for m in METHODS]
        pr = v["rls_minus_modified_kf_rmse_steady"]
        lines.append(f"| {v['description']} ({v['trials']} trials) | " + " | ".join(row)
                     + f" | {' < '.join(v['ranking_steady'])} | {pr['mean']:+.3f} [{pr['ci'][0]:+.3f}, {pr['ci'][1]:+.3f}] |")
    lines += ["", _discussion(s), "", "## Figures", ""]
    for f in s.get("figures", []):
        lines.append(f"![{f}]({f})")
    lines += ["", "Reproduce: `circumnav study relative-localization --trials "
              f"{s['trials']} --seed {s['seed']} --out DIR`.", ""]
    path = os.path.join(out_dir, "report.md")
    with open(path, "w") as f:
        f.write("\n".join(lines))
    return path


def _discussion(s) -> str:
    d = s["methods_detail"]
    best = s["ranking_steady"][0]
    h = s["hypotheses"]
    text = [
        "### Discussion",
        "",
        f"* Measured here, the best steady-state method is **{LABELS[best]}**"
        + (" - unlike the paper's real flights, where RLS was worst (0.63 m)." if best == "rls" else "."),
        f"* The classical KF's estimate lies inside the true circle (steady radial bias {d['kf']['radial_bias_steady']:+.3f} m), "
        "as in Fig. 5(a): the measured delta in H is an errors-in-variables regressor and shrinks p_ij toward zero. "
        f"The modified KF's inflated R lowers the gain on y and with it the shrinkage ({d['modified_kf']['radial_bias_steady']:+.3f} m); "
        f"the bias-compensated KF removes it ({d['bias_compensated_kf']['radial_bias_steady']:+.3f} m).",
        "* The paper's y = (d_k^2 - d_{k-1}^2 - ||delta||^2)/2 equals p_{k-1}' delta, not p_k' delta: the KF and modified KF "
        "see the position one step late (|delta| ~ 0.08 m along the motion on this circle). In the tangential column this "
        "is outweighed by a lead: an estimate shrunk inside the circle but propagated with the (well measured) relative "
        "velocity turns faster than the truth, so the shrinking filters (and RLS, whose forgetting window averages the "
        "inward bias over past, lagging directions) end up ahead. The bias-compensated KF uses the consistent index and "
        "has neither error.",
        "* Whole-run RMSE is dominated by convergence from xhat_0 = 0 at a true range of 4 m (the paper does not say "
        "whether its RMSEs include convergence). Paper vs ours (whole run / steady): "
        + "; ".join(f"{LABELS[m]} {PAPER_RMSE[m]:.2f} vs {d[m]['rmse']:.2f} / {d[m]['rmse_steady']:.2f}" for m in PAPER_RMSE)
        + ".",
        "* Simulation vs real flights: the simulated errors are white (UWB) and unbiased (VIO); real T265 VIO drifts and "
        "real UWB errors are correlated in time (multipath along the circle), range-dependent and NLOS-skewed beyond "
        "Algorithm 1's gate; the real relative height, lever arms and clock offsets are absent here.",
    ]
    for name, hv in h.items():
        pr = hv["rls_minus_modified_kf_rmse_steady"]
        text.append(
            f"* {HYPOTHESIS_SHORT.get(name, name)} ({hv['description']}, {hv['trials']} trials): ranking "
            f"{' < '.join(hv['ranking_steady'])}; RLS - modified KF steady RMSE {pr['mean']:+.3f} m "
            f"[{pr['ci'][0]:+.3f}, {pr['ci'][1]:+.3f}] (negative = RLS better): " + _verdict(pr["ci"]) + ".")
    return "\n".join(text)


def _verdict(ci) -> str:
    if ci[0] > 0:
        return "reverses the order (RLS worse, CI excludes zero), as in the paper's flights"
    if ci[1] < 0:
        return "does not reverse it (RLS still better, CI excludes zero)"
    return "the two are indistinguishable at this trial count"
