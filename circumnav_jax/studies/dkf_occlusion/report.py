"""Figures (matplotlib Figures, saved as PNG) and the Markdown report of the dkf-occlusion study."""

from __future__ import annotations

import os

import numpy as np

from circumnav_jax.studies.output import figure, save_all
from circumnav_jax.studies.dkf_occlusion.setup import ALL, LABELS, METHODS, SINCE_BIN_S, SINCE_BINS, VARIANTS

COLORS = {"event_dkf": "tab:blue", "always_fuse_dkf": "tab:purple", "ci_dkf": "tab:green",
          "local_kf": "tab:red", "centralized_kf": "k", "event_dkf_true_rel": "tab:cyan",
          "always_fuse_dkf_true_rel": "tab:pink"}
THRESHOLD = 0.5


def _shade(ax, t, visible):
    """Grey spans where ``visible`` is False (the occluded intervals)."""
    hidden = ~np.asarray(visible, bool)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], hidden.astype(int), [0]])))
    dt = t[1] - t[0]
    for a, b in zip(edges[::2], edges[1::2]):
        ax.axvspan(t[a] - dt, t[b - 1], color="0.85", lw=0)


def write_figures(out_dir, raw, results, scenario) -> list[str]:
    """Save :func:`figures` as PNGs in ``out_dir``; returns their names."""
    return save_all(figures(raw, results, scenario), out_dir)


def figures(raw, results, scenario) -> dict:
    """``{PNG name: Figure}``: per target variant Fig. 7 (trial 0, per quadrotor) and the mean error vs
    time; RMSE visible/occluded, error since the occlusion began, pooled and per-instant ANEES, and
    the sensitivity bars if run.

    raw: per variant the per-trial arrays; results: the summary's ``variants``."""
    out = {}
    every = scenario.record_every
    for variant in VARIANTS:
        res = raw[variant]
        n_t = res["event_dkf"]["err_t"].shape[1]
        t = (np.arange(n_t) + 1) * every * scenario.dt
        N = res["event_dkf"]["err_t"].shape[2]
        # Fig. 7 in simulation: one trial, per quadrotor
        fig, axes = figure((10, 2.6 * N), N, 1, sharex=True)
        for i, ax in enumerate(np.atleast_1d(axes)):
            vis = res["diag"]["visible_t"][0, :, i]
            _shade(ax, t, vis)
            me = np.where(vis, res["diag"]["meas_err_t"][0, :, i], np.nan)
            ax.plot(t, me, ".", ms=2, color="0.4", label="measurement error $e^m_{i,k}$")
            for m in ("event_dkf", "ci_dkf", "local_kf"):
                ax.plot(t, res[m]["err_t"][0, :, i], color=COLORS[m], lw=1, label=f"{LABELS[m]} $e^e_{{i,k}}$")
            ax.axvline(scenario.burn_in_s, color="gray", ls="--", lw=0.8)
            ax.set_ylabel(f"quad {i + 1} (m)")
            ax.set_ylim(0, max(1.5, float(np.nanpercentile(res["local_kf"]["err_t"][0, :, i], 99)) * 1.1))
        np.atleast_1d(axes)[0].legend(fontsize=7, ncol=2, loc="upper left")
        np.atleast_1d(axes)[-1].set_xlabel("time (s); grey: target occluded from this quadrotor")
        fig.suptitle(f"Fig. 7 in simulation ({variant} target, trial 0): measurement and estimation errors")
        out[f"fig7_{variant}.png"] = fig

        # mean estimation error over trials vs time, quad 1
        fig, ax = figure((10, 3.5))
        occ_frac = 1.0 - res["diag"]["visible_t"][:, :, 0].mean(0)
        ax.fill_between(t, 0, occ_frac * 2.0, color="0.85", lw=0, label="share of trials occluded (x2 m)")
        for m in METHODS:
            ax.plot(t, res[m]["err_t"][:, :, 0].mean(0), color=COLORS[m], lw=1, label=LABELS[m])
        ax.axvline(scenario.burn_in_s, color="gray", ls="--", lw=0.8)
        ax.set_ylim(0, 2.0)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("mean $e^e_{1,k}$ (m)")
        ax.set_title(f"Quadrotor 1, mean over {res['event_dkf']['err_t'].shape[0]} trials ({variant} target)")
        ax.legend(fontsize=7, ncol=3)
        out[f"mean_error_vs_time_{variant}.png"] = fig

    # RMSE visible / occluded with CIs
    fig, axes = figure((12, 4.5), 1, 2, sharey=True)
    x = np.arange(len(ALL))
    for ax, variant in zip(axes, VARIANTS):
        s = results[variant]
        for off, kind, hatch in ((-0.2, "visible", None), (0.2, "occluded", "//")):
            v = np.array([s[f"rmse_{kind}"][m] for m in ALL])
            ci = np.array([s[f"rmse_{kind}_ci"][m] for m in ALL])
            ax.bar(x + off, v, 0.4, yerr=[v - ci[:, 0], ci[:, 1] - v], capsize=2, hatch=hatch,
                   color=[COLORS[m] for m in ALL], alpha=0.75, label=kind)
        ax.axhline(THRESHOLD, color="r", ls=":", lw=1, label="0.5 m")
        ax.set_yscale("log")
        ax.set_xticks(x)
        ax.set_xticklabels([m.replace("_", "\n", 1) for m in ALL], fontsize=7)
        ax.set_title(f"{variant} target: RMSE visible (plain) / occluded (hatched), 95 % CI")
    axes[0].set_ylabel("RMSE of $\\hat p_{i0}$ (m)")
    axes[0].legend(fontsize=8)
    out["rmse_visible_occluded.png"] = fig

    # error vs time since the occlusion began
    fig, axes = figure((12, 4.5), 1, 2, sharey=True)
    tb = (np.arange(SINCE_BINS) + 0.5) * SINCE_BIN_S
    for ax, variant in zip(axes, VARIANTS):
        s = results[variant]
        for m in METHODS:
            r = np.array(s["rmse_since_occlusion"][m])
            ci = np.array(s["rmse_since_occlusion_ci"][m])
            ax.plot(tb, r, "-o", ms=3, color=COLORS[m], label=LABELS[m])
            ax.fill_between(tb, ci[:, 0], ci[:, 1], color=COLORS[m], alpha=0.2)
        ax.axhline(THRESHOLD, color="r", ls=":", lw=1)
        ax.set_xlabel("time since the occlusion began (s)")
        ax.set_title(f"{variant} target: RMSE while occluded (95 % CI over trials)")
    axes[0].set_ylabel("RMSE of $\\hat p_{i0}$ (m)")
    axes[0].legend(fontsize=7)
    out["error_since_occlusion.png"] = fig

    # time-pooled ANEES with 95 % CIs over trials (no chi-square band: the steps and the
    # quadrotors of one trial are correlated, see consistency.py)
    fig, axes = figure((12, 4.5), 1, 2, sharey=True)
    for ax, variant in zip(axes, VARIANTS):
        s = results[variant]
        v = np.array([s["anees"][m] for m in ALL])
        ci = np.array([s["anees_ci"][m] for m in ALL])
        ax.bar(x, v, 0.6, yerr=[v - ci[:, 0], ci[:, 1] - v], capsize=3, color=[COLORS[m] for m in ALL], alpha=0.75)
        ax.axhline(2.0, color="k", ls="--", lw=0.8, label="2 (consistent, 2 dof)")
        ax.set_yscale("log")
        ax.set_xticks(x)
        ax.set_xticklabels([m.replace("_", "\n", 1) for m in ALL], fontsize=7)
        ax.set_title(f"{variant} target: time-pooled position ANEES, 95 % CI over trials", fontsize=9)
    axes[0].legend(fontsize=8)
    out["anees.png"] = fig

    # per-instant ANEES over trials (quadrotor 1) with the per-instant chi-square bounds
    fig, axes = figure((12, 4.5), 1, 2, sharey=True)
    for ax, variant in zip(axes, VARIANTS):
        res = raw[variant]
        n_t = res["event_dkf"]["nees_t"].shape[1]
        t = (np.arange(n_t) + 1) * every * scenario.dt
        occ_frac = 1.0 - res["diag"]["visible_t"][:, :, 0].mean(0)
        ax.fill_between(t, 1e-2, np.where(occ_frac > 0.5, 1e4, 1e-2), color="0.88", lw=0,
                        label="quad 1 occluded (most trials)")
        for m in METHODS:
            ax.plot(t, res[m]["nees_t"][:, :, 0].mean(0), color=COLORS[m], lw=0.8, label=LABELS[m])
        lo, hi = results[variant]["anees_bounds"]
        ax.axhspan(lo, hi, color="gray", alpha=0.4, label="95 % bounds per instant, chi2(2M)/M")
        ax.axvline(scenario.burn_in_s, color="gray", ls="--", lw=0.8)
        ax.set_yscale("log")
        ax.set_ylim(0.3, 300)
        ax.set_xlabel("time (s)")
        ax.set_title(f"{variant} target: quadrotor 1's ANEES over trials, per instant", fontsize=9)
    axes[0].set_ylabel("ANEES (position, 2 dof)")
    axes[0].legend(fontsize=6, ncol=2)
    out["anees_vs_time.png"] = fig

    # sensitivity of the literal DKF to epsilon and Q (if run)
    sens = results["walking"].get("sensitivity")
    if sens:
        fig, ax = figure((8, 4))
        names = list(sens)
        v = [sens[n]["rmse_occluded"]["event_dkf"] for n in names]
        c = [sens[n]["rmse_occluded"]["ci_dkf"] for n in names]
        xs = np.arange(len(names))
        ax.bar(xs - 0.2, v, 0.4, color=COLORS["event_dkf"], label=LABELS["event_dkf"])
        ax.bar(xs + 0.2, c, 0.4, color=COLORS["ci_dkf"], label=LABELS["ci_dkf"])
        ax.axhline(THRESHOLD, color="r", ls=":", lw=1, label="0.5 m")
        ax.set_xticks(xs)
        ax.set_xticklabels(names, fontsize=7, rotation=20)
        ax.set_ylabel("RMSE occluded (m)")
        ax.set_title("Walking target: sensitivity to epsilon and the position entries of Q_i0")
        ax.legend(fontsize=8)
        out["sensitivity_walking.png"] = fig
    return out


def _f(v, nd=3):
    return f"{v:.{nd}f}"


def _g(v):
    return f"{v:.3g}"


def pooled_text(c) -> str:
    """A time-pooled ANEES entry as the report prints it: '2.18 [2.12, 2.25], above 2: optimistic'."""
    where = {"optimistic": "above 2: optimistic", "pessimistic": "below 2: pessimistic",
             "consistent": "contains 2: consistent"}.get(c["verdict"], c["verdict"])
    return f"{_g(c['anees'])} [{_g(c['ci'][0])}, {_g(c['ci'][1])}], {where}"


def _cell(c) -> str:
    return f"{_g(c['anees'])} [{_g(c['ci'][0])}, {_g(c['ci'][1])}] {c['verdict']}"


def _cov(per_quad) -> str:
    """Per-instant coverage per quadrotor, 'q1 / q2 (tolerance)', with the side it fails on."""
    if not per_quad or per_quad[0]["instants"] == 0:
        return "-"
    parts = []
    for c in per_quad:
        side = "" if c["ok"] else (f" ({c['above']:.2f} above)" if c["above"] >= c["below"] else f" ({c['below']:.2f} below)")
        parts.append(f"{c['coverage']:.2f}{side}")
    tol = max(c["tolerance"] for c in per_quad)
    return " / ".join(parts) + f"; 0.95 +- {tol:.2f}"


def _table(s, methods):
    lines = ["| method | RMSE visible [95 % CI] | RMSE occluded [95 % CI] | ANEES [95 % CI over trials] | verdict |",
             "|---|---|---|---|---|"]
    for m in methods:
        v, vc = s["rmse_visible"][m], s["rmse_visible_ci"][m]
        o, oc = s["rmse_occluded"][m], s["rmse_occluded_ci"][m]
        c = s["consistency"][m]["all"]
        lines.append(f"| {LABELS[m]} | {_f(v)} [{_f(vc[0])}, {_f(vc[1])}] | {_f(o)} [{_f(oc[0])}, {_f(oc[1])}] | "
                     f"{_g(c['anees'])} [{_g(c['ci'][0])}, {_g(c['ci'][1])}] | {c['verdict']} |")
    return lines


def _consistency_table(s, methods):
    lines = ["| method | ANEES all steps | ANEES visible | ANEES occluded | per-instant coverage, all | "
             "per-instant coverage, occluded |", "|---|---|---|---|---|---|"]
    for m in methods:
        c, cv = s["consistency"][m], s["instant_coverage"][m]
        lines.append(f"| {LABELS[m]} | {_cell(c['all'])} | {_cell(c['visible'])} | {_cell(c['occluded'])} | "
                     f"{_cov(cv['all'])} | {_cov(cv['occluded'])} |")
    return lines


def write_report(out_dir, summary, scenario) -> str:
    s = summary
    st, wk = s["variants"]["still"], s["variants"]["walking"]
    lo, hi = st["anees_bounds"]
    lines = [
        "# dkf-occlusion: target estimation under occlusion (paper Sec. V-B, Fig. 7), in simulation",
        "",
        f"{s['trials']} Monte-Carlo trials per variant, seed {s['seed']}, {s['dtype']}, {s['duration_s']:.0f} s each "
        f"(metrics after {s['burn_in_s']:.0f} s of burn-in), {s['seconds']:.1f} s for the study.",
        "",
        "Set-up: two quadrotors on a 2 m circle about the target (30 s a revolution, opposite each other, yaw at the "
        "target); a 1.4 m x 0.2 m box 0.9 m from the target hides it from one quadrotor at a time "
        f"({st['occlusions_per_quad_per_trial']:.1f} occlusions per quadrotor per trial after burn-in, "
        f"{st['mean_occlusion_s']:.1f} s each, {100 * st['occluded_share']:.0f} % of the steps). "
        "Each quadrotor runs Algorithm 1 and the paper's modified KF to its neighbour on simulated UWB/VIO, and its target "
        "filter on its stereo measurement (sigma 0.05 + 0.01 r^2 m) and the neighbour's messages. The walking variant: "
        "0.5 m/s, a 90 deg turn (2 s, alternately left and right) in the middle of every occlusion, the box carried with "
        "the target. "
        f"All target filters share Q_i0 = diag({', '.join(f'{q:.3g}' for q in s['dkf_q'])}) (velocity entries matched to "
        f"the simulated 0.2 m/s^2 and 0.05 m/s^2 disturbances) and epsilon = {s['epsilon']}; nothing was tuned per method.",
        "",
        "RMSE is over steps (pooled over both quadrotors) with 95 % CIs over trials.",
        "",
        "Consistency (position NEES, 2 dof). *Time-pooled*: the ANEES is the mean NEES over the steps after "
        "burn-in, both quadrotors and all trials; its 95 % CI is a t interval over the independent trials (ratio "
        "estimator). The trial is the unit because a filter's error persists over many steps and the two quadrotors "
        "watch the same target and exchange estimates: chi-square bounds for the mean of trials x quadrotors x steps "
        "independent values would be far too narrow and are not used. Verdict: *consistent* if 2 lies inside the CI, "
        "*optimistic* if the CI lies above 2 (errors larger than the filter's covariance says), *pessimistic* if "
        "below. *Per instant*: one quadrotor's NEES at one instant over the trials are independent, so "
        f"chi2(2 M)/M bounds [{lo:.3f}, {hi:.3f}] (M = {s['trials']}) hold at each instant; the coverage is the "
        "share of the recorded instants after burn-in inside them (quadrotor 1 / quadrotor 2), expected 0.95 within "
        "the stated binomial tolerance (on an effective number of instants, since neighbouring instants are "
        "correlated); where it fails, the share above (optimistic) or below (pessimistic) the bounds is given. "
        "Visible / occluded: the steps on which the quadrotor sees / does not see the target (per instant: the "
        "trials in that phase, at instants where at least half are).",
        "",
        "## Stationary target",
        "",
        *_table(st, ALL),
        "",
        "## Walking target (0.5 m/s, turns while hidden)",
        "",
        *_table(wk, ALL),
        "",
        "## Consistency by phase: time-pooled ANEES [95 % CI over trials] and per-instant coverage",
        "",
        "Stationary target:",
        "",
        *_consistency_table(st, ALL),
        "",
        "Walking target:",
        "",
        *_consistency_table(wk, ALL),
        "",
        "## What the issue asks, as measured",
        "",
        "| check | measured | holds |",
        "|---|---|---|",
    ]
    for variant, v in (("still", st), ("walking", wk)):
        for m in ("event_dkf", "ci_dkf"):
            o = v["rmse_occluded"][m]
            lines.append(f"| {variant}: {LABELS[m]} RMSE while occluded < 0.5 m | {_f(o)} m | {'yes' if o < THRESHOLD else 'NO'} |")
    for m in ("event_dkf", "ci_dkf"):
        ratio = wk["rmse_occluded"]["local_kf"] / wk["rmse_occluded"][m]
        lines.append(f"| walking: local KF occluded RMSE >= 2x {LABELS[m]}'s | {ratio:.2f}x | {'yes' if ratio >= 2 else 'NO'} |")
    pv = st["paired"]["visible_event_minus_always"]
    pw = wk["paired"]["visible_event_minus_always"]
    ptr = st["paired"]["visible_event_minus_always_true_rel"]
    lines += [
        "",
        "## The trigger: event-triggered minus always-fuse, visible intervals (paired, per-trial RMSE)",
        "",
        "| variant | relative state | mean (m) | 95 % CI | p |",
        "|---|---|---|---|---|",
        f"| still | modified KF estimate | {pv['mean']:+.4f} | [{pv['ci'][0]:+.4f}, {pv['ci'][1]:+.4f}] | {pv['p_value']:.2g} |",
        f"| walking | modified KF estimate | {pw['mean']:+.4f} | [{pw['ci'][0]:+.4f}, {pw['ci'][1]:+.4f}] | {pw['p_value']:.2g} |",
        f"| still | true (diagnostic) | {ptr['mean']:+.4f} | [{ptr['ci'][0]:+.4f}, {ptr['ci'][1]:+.4f}] | {ptr['p_value']:.2g} |",
        "",
        f"Share of steps on indirect measurements (event-triggered DKF): {100 * st['indirect_share']:.1f} % (still), "
        f"{100 * wk['indirect_share']:.1f} % (walking); consensus-only {100 * st['consensus_only_share']:.1f} %, "
        f"predict-only {100 * st['predict_only_share']:.1f} % (the other quadrotor always saw the target here).",
        "",
        _discussion(s),
        "",
    ]
    sens = st.get("sensitivity") or wk.get("sensitivity")
    if sens:
        lines += ["## Sensitivity of the walking-target result (literal DKF vs covariance intersection)", "",
                  "| setting | trials | event DKF occluded | event DKF ANEES [95 % CI] | CI DKF occluded | "
                  "CI DKF ANEES [95 % CI] | local KF occluded |",
                  "|---|---|---|---|---|---|---|"]
        for n, v in sens.items():
            ae, ac = v["anees_ci"]["event_dkf"], v["anees_ci"]["ci_dkf"]
            lines.append(f"| {n} | {v['trials']} | {_f(v['rmse_occluded']['event_dkf'])} | {_g(v['anees']['event_dkf'])} "
                         f"[{_g(ae[0])}, {_g(ae[1])}] {v['anees_verdict']['event_dkf']} | "
                         f"{_f(v['rmse_occluded']['ci_dkf'])} | {_g(v['anees']['ci_dkf'])} [{_g(ac[0])}, {_g(ac[1])}] "
                         f"{v['anees_verdict']['ci_dkf']} | {_f(v['rmse_occluded']['local_kf'])} |")
        lines.append("")
    lines += ["## Figures", ""]
    for f in s.get("figures", []):
        lines.append(f"![{f}]({f})")
    lines += ["", f"Reproduce: `circumnav study dkf-occlusion --trials {s['trials']} --seed {s['seed']} --out DIR`.", ""]
    path = os.path.join(out_dir, "report.md")
    with open(path, "w") as f:
        f.write("\n".join(lines))
    return path


def _verdict_list(v, verdict):
    return ", ".join(LABELS[m] for m in ALL if v["consistency"][m]["all"]["verdict"] == verdict) or "none"


def _mixed(s) -> str:
    """Filters whose pooled verdict is optimistic while most instants lie below the per-instant
    bounds (quadrotor 1): the time average is carried by a minority of instants."""
    out = []
    for v in VARIANTS:
        for m in ALL:
            c, q = s["variants"][v]["consistency"][m]["all"], s["variants"][v]["instant_coverage"][m]["all"][0]
            if c["verdict"] == "optimistic" and q["below"] > q["above"]:
                out.append(f"{LABELS[m]} ({v}: {q['below']:.2f} of the instants below, {q['above']:.2f} above)")
    if not out:
        return ""
    return ("Optimistic on the time average although most instants lie below the per-instant bounds (quadrotor 1), "
            "so a minority of instants carries the average (see the per-instant ANEES figure): "
            + "; ".join(out) + ". ")


def _discussion(s) -> str:
    st, wk = s["variants"]["still"], s["variants"]["walking"]
    pv = st["paired"]["visible_event_minus_always"]
    ptr = st["paired"]["visible_event_minus_always_true_rel"]
    lifted = [LABELS[m] for m in ALL if wk["anees"][m] > st["anees"][m]]
    lifted = ("every ANEES" if len(lifted) == len(ALL) else
              f"the ANEES of {', '.join(lifted)}" if lifted else "no ANEES")
    cen = st["consistency"]["centralized_kf"]["all"]
    if cen["verdict"] == "pessimistic":
        oracle = (f"The oracle on the still target: {pooled_text(cen)}; the shared Q_i0 includes the "
                  "quadrotors' 0.2 m/s^2 disturbance, which its target state does not have.")
    else:
        oracle = f"The oracle on the still target: {pooled_text(cen)}."
    ed = {v: s["variants"][v]["consistency"]["event_dkf"]["all"] for v in VARIANTS}
    text = [
        "### Discussion",
        "",
        "* **Consistency** (time-pooled ANEES over all steps after burn-in, 95 % CI over trials; the tables above "
        "give every phase and the per-instant coverage). "
        f"Consistent (2 inside the CI): {_verdict_list(st, 'consistent')} (still); "
        f"{_verdict_list(wk, 'consistent')} (walking). Optimistic: {_verdict_list(st, 'optimistic')} (still); "
        f"{_verdict_list(wk, 'optimistic')} (walking). Pessimistic: {_verdict_list(st, 'pessimistic')} (still); "
        f"{_verdict_list(wk, 'pessimistic')} (walking). "
        "The walking target's turns (about 0.4 m/s^2 for 2 s) are manoeuvres no filter models (Q_i0 covers the jitter "
        f"and the quadrotors' disturbance); walking is above still for {lifted}. {_mixed(s)}{oracle} "
        "The paper's update (eq:updateDKF) adds the neighbour's whole "
        "prior information sum_j (P^j)^-1 to its own every step, while the neighbour's prior already contains this "
        "agent's information from the step before (DESIGN pitfall 5): the information is counted again and again, "
        f"P^+ collapses to about the size of Q_i0, and the ANEES is {pooled_text(ed['still'])} (still) and "
        f"{pooled_text(ed['walking'])} (walking). An over-confident filter gives its own measurements little weight, "
        "so after the target turns it lags: this, not the trigger, is why the literal DKF misses 0.5 m in the walking "
        f"variant ({_f(wk['rmse_occluded']['event_dkf'])} m while occluded, {_f(wk['rmse_visible']['event_dkf'])} m even "
        f"while visible, against {_f(wk['rmse_visible']['local_kf'])} m for the local KF).",
        "* **Better relative estimates make the literal update worse.** Fed the true relative state (covariance 1e-4 I) "
        f"instead of the modified KF's, the literal event-triggered DKF's RMSE grows to "
        f"{_f(st['rmse_visible']['event_dkf_true_rel'])} m (still) and {_f(wk['rmse_visible']['event_dkf_true_rel'])} m "
        "(walking): a small P_ij makes P^j = P^-_j0 + P^+_ij small and the double counting larger. The modified KF's "
        "conservative P_ij is what keeps the paper's filter usable.",
        "* **Covariance intersection** (ci_dkf: the paper's trigger; its own direct measurement by a Kalman update, "
        "the indirect measurement and the neighbour's indirect prior by covariance intersection, fast-CI weights "
        "~ 1/tr P). The indirect measurement's error is mostly the relative filter's, which changes slowly; fused by "
        "Kalman updates at 10 Hz it would be counted as new information every step. CI never counts it twice; it is "
        "conservative only if its inputs are (the relative filter's covariance, the target model). Measured, while "
        f"occluded: {pooled_text(st['consistency']['ci_dkf']['occluded'])} (still), "
        f"{pooled_text(wk['consistency']['ci_dkf']['occluded'])} (walking); over all steps "
        f"{pooled_text(st['consistency']['ci_dkf']['all'])} (still), {pooled_text(wk['consistency']['ci_dkf']['all'])} "
        f"(walking). Its occluded RMSE is {_f(st['rmse_occluded']['ci_dkf'])} m (still) and "
        f"{_f(wk['rmse_occluded']['ci_dkf'])} m (walking), against {_f(st['rmse_occluded']['event_dkf'])} m and "
        f"{_f(wk['rmse_occluded']['event_dkf'])} m for the paper's DKF.",
        f"* **Local KF.** Coasting on u_i alone while the quadrotor's own 0.2 m/s^2 disturbance is unobserved, its "
        f"occluded RMSE is {_f(st['rmse_occluded']['local_kf'])} m for the still target and "
        f"{_f(wk['rmse_occluded']['local_kf'])} m for the walking one; see the error-since-occlusion figure for how it "
        "grows through an occlusion.",
        f"* **Centralized oracle** ({_f(st['rmse_occluded']['centralized_kf'])} m / {_f(wk['rmse_occluded']['centralized_kf'])} m "
        "occluded) is the lower bound: it knows both true positions, so an occlusion of one quadrotor costs it little.",
        f"* **The trigger.** During visible intervals the event-triggered and always-fuse DKFs differ only by the "
        f"neighbour's indirect measurement z^j = q_j0 + phat_ij. Its error ({_f(st['indirect_measurement_rmse'])} m RMSE) "
        f"is about {st['indirect_measurement_rmse'] / st['direct_measurement_rmse']:.1f}x the direct measurement's "
        f"({_f(st['direct_measurement_rmse'])} m) and is dominated by the relative filter's error "
        f"({_f(st['relative_filter_rmse'])} m RMSE, biased inward as in the relative-localization study); its assigned "
        "covariance Sigma_q + P_ij gives it a small weight, so the paired difference is "
        f"{pv['mean']:+.4f} m [{pv['ci'][0]:+.4f}, {pv['ci'][1]:+.4f}] (negative: the trigger helps) for the still target "
        f"and {wk['paired']['visible_event_minus_always']['mean']:+.4f} m for the walking one: statistically clear, "
        "practically negligible. With the true relative state the sign is "
        f"{'reversed' if np.sign(ptr['mean']) != np.sign(pv['mean']) else 'the same'} ({ptr['mean']:+.4f} m): "
        "the paper's argument that indirect measurements are worse than direct ones rests on the relative filters' error.",
    ]
    return "\n".join(text)
