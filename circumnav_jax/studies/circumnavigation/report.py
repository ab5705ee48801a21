"""Figures (matplotlib Figures, saved as PNG) and the Markdown report of the circumnavigation study.

:func:`figures` draws the study's figures (what :func:`write_figures` saves); :func:`tuning_figures`
those of a gain-tuning result (:func:`circumnav_jax.experiment.tuning.tune`).
"""

from __future__ import annotations

import os

import numpy as np

from circumnav_jax.studies.output import figure, save_all
from circumnav_jax.studies.circumnavigation.setup import N_SLOTS, OCCLUDERS, REFORM_TOL_DEG, STEADY_S, T_FAIL, WAYPOINTS

COLORS = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:gray"]



def write_figures(out_dir, raw, scenario) -> list[str]:
    """Save :func:`figures` as PNGs in ``out_dir``; returns their names."""
    return save_all(figures(raw, scenario), out_dir)


def figures(raw, scenario) -> dict:
    """``{PNG name: Figure}``: Fig. 8 trajectories (failure run, trial 0); radius, spacing and
    target-estimate errors vs time (median, 5-95 % band); spacing error vs time per swarm size.

    raw: per run name (``failure``, ``no_failure``, ``n2``..) the per-trial arrays of the study."""
    from matplotlib.patches import Circle

    out = {}
    every = scenario.record_every
    res = raw["failure"]
    t = (np.arange(res["spacing_t"].shape[1]) + 1) * every * scenario.dt

    # Fig. 8 in simulation: top-down trajectories with snapshots t0..t4 (trial 0)
    xy, tg, alive = res["xy_t"][0], res["target_t"][0], res["alive_t"][0]
    present = alive[0]
    fig, ax = figure((12, 5))
    for c in OCCLUDERS:
        ax.add_patch(Circle(c[:2], c[2], color="0.6"))
    ax.plot(WAYPOINTS[:, 0], WAYPOINTS[:, 1], ":", color="0.7", lw=1)
    ax.plot(tg[:, 0], tg[:, 1], "k-", lw=2, label="target")
    for i in np.flatnonzero(present):
        a = alive[:, i]
        ax.plot(xy[a, i, 0], xy[a, i, 1], color=COLORS[i], lw=0.8, label=f"quadrotor {i + 1}")
    snaps = {"t0": 0.0, "t1": STEADY_S, "t2": T_FAIL, "t3": T_FAIL + STEADY_S, "t4": t[-1]}
    for name, ts in snaps.items():
        k = min(int(np.searchsorted(t, ts)), len(t) - 1)
        live = np.flatnonzero(alive[k] & present)
        ax.plot(tg[k, 0], tg[k, 1], "k*", ms=12)
        ax.annotate(name, tg[k], textcoords="offset points", xytext=(0, 10), ha="center")
        pts = xy[k, live]
        ax.plot(pts[:, 0], pts[:, 1], "o", color="k", ms=4)
        if len(live) > 1:
            order = np.argsort(np.arctan2(pts[:, 1] - tg[k, 1], pts[:, 0] - tg[k, 0]))
            loop = np.concatenate([order, order[:1]])
            ax.plot(pts[loop, 0], pts[loop, 1], "k-", lw=0.6)
        for i in np.flatnonzero(present & ~alive[k]):
            ax.plot(xy[k, i, 0], xy[k, i, 1], "x", color=COLORS[i], ms=8)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"Fig. 8 in simulation (trial 0): quadrotor {2} fails at t2 = {T_FAIL:.0f} s (x: failed)")
    ax.legend(fontsize=8, loc="upper right")
    out["fig8_trajectories.png"] = fig

    # radius error, spacing error, target-estimate error vs time (median and 5-95 % over trials)
    fig, axes = figure((10, 8), 3, 1, sharex=True)
    for ax, key, label in zip(axes, ("radius_t", "spacing_t", "est_t"),
                              ("radius error RMS over live quads (m)", "spacing error (deg)",
                               "target-estimate error (m)")):
        for name, color in (("failure", "tab:red"), ("no_failure", "tab:blue")):
            v = raw[name][key]
            ax.plot(t, np.median(v, 0), color=color, label=name.replace("_", " "))
            lo, hi = np.percentile(v, [5, 95], axis=0)
            ax.fill_between(t, lo, hi, color=color, alpha=0.2)
        ax.axvline(T_FAIL, color="k", ls="--", lw=0.8)
        ax.axvline(STEADY_S, color="gray", ls=":", lw=0.8)
        ax.set_ylabel(label)
    axes[1].axhline(REFORM_TOL_DEG, color="k", lw=0.6)
    axes[1].set_ylim(0, 60)
    axes[0].legend(fontsize=8)
    axes[-1].set_xlabel("time (s); dashed: failure at t2")
    fig.suptitle(f"Median and 5-95 % band over {raw['failure']['spacing_t'].shape[0]} trials")
    out["errors_vs_time.png"] = fig

    # swarm-size adaptation
    ns = [n for n in range(2, N_SLOTS + 1) if f"n{n}" in raw]
    fig, ax = figure((8, 4))
    for n in ns:
        v = raw[f"n{n}"]["spacing_t"]
        ax.plot(t, np.median(v, 0), color=COLORS[n - 2 if n - 2 < len(COLORS) else 0], label=f"N = {n}")
    ax.axhline(REFORM_TOL_DEG, color="k", lw=0.6)
    ax.set_ylim(0, 60)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("spacing error (deg), median")
    ax.set_title("Swarm-size adaptation: spacing error vs time, no failure")
    ax.legend(fontsize=8, ncol=4)
    out["spacing_vs_n.png"] = fig
    return out


def tuning_figures(result) -> dict:
    """``{name: Figure}`` of a :func:`~circumnav_jax.experiment.tuning.tune` result: ``"loss_curve"``
    (training and validation objective per step), ``"improvement"`` (paired improvement over the
    defaults per test scenario, 95 % CI), ``"terms"`` (the held-out objective's terms, default vs tuned)."""
    lc, ev = result["loss_curve"], result["evaluation"]
    fig, ax = figure((7, 3.5))
    ax.plot(lc["step"], lc["loss"], lw=0.8, alpha=0.7, label="training batch (fresh trials each step)")
    ax.plot(lc["val_step"], lc["val_loss"], "o-", label="validation (fixed trials)")
    ax.axvline(result["best_step"], color="k", ls=":", label="chosen")
    ax.set_xlabel("optimiser step")
    ax.set_ylabel("objective J (surrogate)")
    ax.legend()
    ax.grid(alpha=0.3)
    out = {"loss_curve": fig}

    names = list(ev)
    imp = np.array([ev[k]["improvement"] for k in names])
    lo, hi = np.array([ev[k]["ci"] for k in names]).T
    fig, ax = figure((7, 3.5))
    ax.bar(names, 100 * imp, yerr=[100 * (imp - lo), 100 * (hi - imp)], capsize=4)
    ax.axhline(0, color="k", lw=0.8)
    ax.set_ylabel("improvement over defaults (%)")
    ax.set_title("paired over the test trials, 95 % CI")
    ax.grid(alpha=0.3, axis="y")
    out["improvement"] = fig

    h = ev["held-out"]
    terms = list(h["terms_default"])
    x = np.arange(len(terms))
    fig, ax = figure((7, 3.5))
    ax.bar(x - 0.2, [h["terms_default"][t] for t in terms], 0.4, label="default")
    ax.bar(x + 0.2, [h["terms_tuned"][t] for t in terms], 0.4, label="tuned")
    ax.set_xticks(x, terms)
    ax.set_yscale("log")
    ax.set_ylabel("mean term (unweighted), held out")
    ax.legend()
    out["terms"] = fig
    return out


def write_report(out_dir, s) -> str:
    f, nf = s["failure"], s["no_failure"]

    def row(name, v):
        return (f"| {name} | {v['trials']} | {v['radius_rms']:.3f} | {v['spacing_err_deg']:.1f} | "
                f"{v['reform_seconds']:.1f} ({100 * v['reform_within_30s_share']:.0f} % <= 30 s) | "
                f"{v['target_rmse']:.3f} | {v['min_separation']:.2f} | {v['control_effort']:.3f} | "
                f"{100 * v['success_rate']:.1f} % |")

    lines = [
        "# circumnavigation: closed loop with a walking target and a failure (paper Sec. V-C, Fig. 8), in simulation",
        "",
        f"{s['trials']} trials (N = 2..8: {next(iter(s['per_n'].values()))['trials']} each), seed {s['seed']}, "
        f"{s['dtype']}, target filter `{s['target_filter']}`, {s['seconds']:.1f} s.",
        "",
        "Gains: " + ", ".join(f"{k} = {v:g}" for k, v in s["control"].items()) + ".",
        "",
        "Definitions (truth side, live quadrotors): radius error RMS after 30 s; spacing error = the largest "
        "|gap - 360/N| between angularly adjacent quadrotors, averaged over the steady steps (after 30 s, without "
        "the 30 s after the failure); re-formation = seconds after the failure until the spacing error stays below "
        "10 deg for 10 s (median over trials; without a failure, from t = 0); minimum separation = the smallest "
        "distance between live quadrotors over all trials and steps; effort = mean ||u||^2; success = re-formed "
        "within 30 s (without a failure: spacing error below 10 deg over the last 10 s), separation above 0.5 m, "
        "radius RMS below 0.35 m and target RMSE below 0.5 m in the trial.",
        "",
        "| run | trials | radius RMS (m) | spacing error (deg) | re-formation (s) | target RMSE (m) | min separation (m) | effort | success |",
        "|---|---|---|---|---|---|---|---|---|",
        row("3 quadrotors, failure at 60 s", f),
        row("3 quadrotors, no failure", nf),
    ]
    for n, v in s["per_n"].items():
        lines.append(row(f"N = {n}, no failure", v))
    lines += [
        "",
        "## What the issue asks, as measured (failure run)",
        "",
        "| check | measured | holds |",
        "|---|---|---|",
        f"| radius error RMS < 0.35 m | {f['radius_rms']:.3f} [{f['radius_rms_ci'][0]:.3f}, {f['radius_rms_ci'][1]:.3f}] | {'yes' if f['radius_rms'] < 0.35 else 'NO'} |",
        f"| spacing within 10 deg within 30 s after the failure | {100 * f['reform_within_30s_share']:.1f} % of trials (median {f['reform_seconds']:.1f} s) | {'yes' if f['reform_within_30s_share'] >= 0.95 else 'NO'} |",
        f"| target-estimate RMSE < 0.5 m | {f['target_rmse']:.3f} | {'yes' if f['target_rmse'] < 0.5 else 'NO'} |",
        f"| minimum inter-agent distance > 0.5 m | {f['min_separation']:.2f} m | {'yes' if f['min_separation'] > 0.5 else 'NO'} |",
        f"| success rate >= 95 % | {100 * f['success_rate']:.1f} % [{100 * f['success_rate_ci'][0]:.1f}, {100 * f['success_rate_ci'][1]:.1f}] | {'yes' if f['success_rate'] >= 0.95 else 'NO'} |",
    ]
    for n, v in s["per_n"].items():
        lines.append(f"| N = {n}: steady spacing error < 10 deg | {v['spacing_err_deg']:.1f} deg | {'yes' if v['spacing_err_deg'] < 10 else 'NO'} |")
    lines += [
        "",
        "## Choices where the paper is silent",
        "",
        f"* Target filter: `{s['target_filter']}`. The default is the covariance-intersection variant of the "
        "event-triggered DKF; the paper's literal update double-counts the neighbours' information and lags a "
        "walking target (dkf-occlusion study). `--target-filter event_dkf` runs the loop with the literal one.",
        "* Failure: the failed quadrotor stops sending, stops moving and leaves the formation's plane (it no longer "
        "ranges, occludes or collides); the others drop it after 1 s without a message and re-derive N and G.",
        "* Phases are relayed: each message carries the freshest phase the sender knows of every agent, so an agent "
        "that loses its link to one neighbour still knows that neighbour's phase through another and does not claim "
        "its slot (without the relay, total loss on one link made two quadrotors converge to the same point). A "
        "neighbour whose own messages stopped leaves the control sum u1 (its relative filter only predicts).",
        "* Initial relative estimates: the true relative position plus N(0, 0.3 m) per axis (\"initial positions "
        "approximately known\", paper Sec. V-A), P0 = diag(0.09, 0.09, 1, 1); the DKF starts from the first stereo "
        "measurement and the phases from each agent's own estimated bearing.",
        "* Occluders block only the camera's line of sight (the quadrotors fly above them).",
        "",
        "The spikes in the errors-vs-time figure at about 37, 73 and 108 s are the path's corners and its end (the "
        "target turns by about 50 deg or stops): no filter models the manoeuvre, so the target estimate and with it "
        "the formation lag for a few seconds. The spikes between 15 and 50 s in the target-estimate error are "
        "occlusions by the trees along the path.",
    ]
    lines += ["", "## Figures", ""]
    for fig in s.get("figures", []):
        lines.append(f"![{fig}]({fig})")
    lines += ["", f"Reproduce: `circumnav study circumnavigation --trials {s['trials']} --seed {s['seed']} --out DIR`.", ""]
    path = os.path.join(out_dir, "report.md")
    with open(path, "w") as fh:
        fh.write("\n".join(lines))
    return path
