"""Gradient-based gain tuning through the closed loop, with optax.

The paper tunes its gains by hand. Here the gains (and the filter parameters the loop uses)
are found by gradient descent on the mean of a closed-loop objective over M noisy trials,
differentiating the whole of :func:`circumnav_jax.sim.closed_loop.simulate_closed_loop`: UWB
preprocessing, the relative filters, the DKF, the oscillator and the controller.

Objective (per trial, averaged over the steps of the horizon and the live quadrotors):

  J = w_r (||p_i - p_0|| - rho)^2 + w_s rho^2 mean_gaps (gap - 2 pi / N)^2
      + w_t ||phat_i0 - p_i0||^2 + w_u ||u_i||^2,

radius error (m^2), spacing error as arc length on the circle (m^2; the gaps between
angularly adjacent live quadrotors about the target), target-estimate error (m^2) and
control effort ((m/s^2)^2). Weights :class:`Weights` (default 1, 1, 1, 0.01).

Where the loop is not differentiable:
* the saturation s(U, u) = min(U, ||u||) u / ||u|| has a kink at ||u|| = U: the gradient is
  taken through its smooth surrogate (1 + (||u||/U)^p)^(-1/p) u with sharpness p
  (:func:`formation_control.saturate_xy`, default p = 20);
* visibility (field of view, occluders), the event trigger, the UWB gate of Algorithm 1,
  packet loss and the liveness timeout are piecewise constant in the parameters: their
  derivative is zero almost everywhere and the gradient is the pathwise one with these
  events held fixed (no soft surrogate: a soft visibility edge would change the filters'
  equations). The expected loss is smooth in the parameters, the pathwise gradient ignores
  the jumps; :func:`Tuner.evaluate` reports the exact loss (p = None, what flies) beside the
  surrogate so the gap is measured, and held-out results use the exact loss.
Reverse mode stores one carry a step (``remat``; plus the step's visibility mask and UWB
ranges, ``closed_loop.REMAT_SAVED``): memory O(T x trials x carry).

Two parameters have no pathwise gradient in the default loop: k_psi (yaw acts only through
visibility) and epsilon (the default covariance-intersection DKF does not use it; tune it
with ``target_filter="event_dkf"``, the paper's DKF).

Parameters (:data:`TUNABLE`) are tuned through unconstrained coordinates z: log for
positive gains and scalings (v = v0 exp(z)), logit for (0, 1) (v = sigmoid(z)); any subset
is tuned, the rest frozen at the scenario's values.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import subprocess
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["TUNABLE", "ALIASES", "Weights", "Tunable", "Problem", "problem", "EVAL_VARIANTS", "TuneConfig",
           "Tuner", "canonical_names", "tune", "apply_tuned", "load_tuned", "paired_improvement", "grid_search",
           "gradient_check", "minimise", "objective_reduce", "TERMS"]


# ---- what can be tuned --------------------------------------------------------------------

class Tunable(NamedTuple):
    """A tunable scalar: where it lives in (params, cl), how it is constrained.

    kind: "positive" (v = v0 exp(z)), "unit" (v in (0, 1), v = sigmoid(z)) or "scale" (a
    positive factor s = exp(z) multiplying an array field, reported as s).
    """

    path: tuple  # field path in CircumnavigationArgs, e.g. ("cl", "control", "kp")
    kind: str
    doc: str


TUNABLE = {
    "kp": Tunable(("cl", "control", "kp"), "positive", "formation PD gain kp of u1"),
    "kv": Tunable(("cl", "control", "kv"), "positive", "formation PD gain kv of u1"),
    "k_rho": Tunable(("cl", "control", "k_rho"), "positive", "radius gain k_rho of u2"),
    "k_psi": Tunable(("cl", "control", "k_psi"), "unit", "yaw gain per step, in (0, 1)"),
    "U1": Tunable(("cl", "control", "u1_max"), "positive", "saturation bound U1 of u1 (m/s^2)"),
    "U2": Tunable(("cl", "control", "u2_max"), "positive", "saturation bound U2 of u2 (m/s^2)"),
    "g": Tunable(("cl", "control", "g"), "positive", "oscillator coupling G_l for this swarm size"),
    "a": Tunable(("params", "filt", "a"), "unit", "tanh rate a of the modified KF, in (0, 1)"),
    "epsilon": Tunable(("cl", "dkf", "epsilon"), "unit",
                       "DKF consensus gain epsilon, in (0, 1) (used by the paper's DKF, --target-filter event_dkf; "
                       "the default covariance-intersection DKF has no epsilon)"),
    "q_scale": Tunable(("params", "filt", "q"), "scale", "factor on the relative filters' process noise Q"),
    "sigma_star_scale": Tunable(("params", "filt", "sigma_star"), "scale",
                                "factor on the relative filters' measurement-noise sigmas sigma*"),
    "sigma_delta_scale": Tunable(("params", "filt", "sigma_delta"), "scale",
                                 "factor on the relative filters' VIO-noise sigmas sigma_delta"),
    "dkf_q_scale": Tunable(("cl", "dkf", "q"), "scale", "factor on the DKF's process noise Q_i0"),
}
ALIASES = {"krho": "k_rho", "kpsi": "k_psi", "u1": "U1", "u2": "U2", "G": "g", "eps": "epsilon"}


def canonical_names(names) -> tuple:
    """Tunable names (aliases resolved, order kept); a clear error for an unknown or repeated one."""
    out = []
    for n in (names.split(",") if isinstance(names, str) else names):
        n = n.strip()
        c = ALIASES.get(n, n)
        if c not in TUNABLE:
            raise ValueError(f"unknown tunable parameter {n!r}; choose from {', '.join(TUNABLE)} "
                             f"(aliases: {', '.join(f'{a}={b}' for a, b in ALIASES.items())})")
        if c in out:
            raise ValueError(f"tunable parameter {n!r} given twice")
        out.append(c)
    if not out:
        raise ValueError("no parameters to tune")
    return tuple(out)


def _get(args, path):
    from circumnav_jax.experiment.sweep import _nested

    return _nested(path)[0](args)


def _put(args, path, v):
    from circumnav_jax.experiment.sweep import _nested

    return _nested(path)[1](args, v)


def _constrain(kind: str, z, base, xp):
    """The value of a tunable at unconstrained z (NumPy or jax.numpy ``xp``): sigmoid(z) for
    "unit", base exp(z) for "positive", the factor exp(z) for "scale"."""
    if kind == "unit":
        return jax.nn.sigmoid(z) if xp is jnp else 1 / (1 + np.exp(-z))
    return (base if kind == "positive" else 1.0) * xp.exp(z)


class Weights(NamedTuple):
    """Weights of the objective's terms (see the module docstring)."""

    radius: float = 1.0
    spacing: float = 1.0
    target: float = 1.0
    effort: float = 0.01


# ---- scenarios ----------------------------------------------------------------------------

class Problem(NamedTuple):
    """A closed-loop scenario to tune on or evaluate: static ``scenario`` (horizon, N) and the
    array arguments (params, cl) as :class:`~circumnav_jax.experiment.sweep.CircumnavigationArgs`."""

    name: str
    scenario: object
    args: object


EVAL_VARIANTS = {
    "held-out": "the tuning scenario, other seeds",
    "noise-x2": "UWB, VIO and stereo noise doubled",
    "failure": "quadrotor 1 fails at half the horizon",
    "packet-loss": "30 % of messages lost on every link",
}
"""The scenarios the tuned gains are evaluated on (held-out seeds; the last three were not tuned on)."""


def problem(name: str = "circumnavigation", horizon_s: float = 60.0, n_agents: int = 3, variant: str = "held-out",
            dtype=np.float64) -> Problem:
    """The tuning scenario: the circumnavigation study's walking target past occluders with
    ``n_agents`` quadrotors and no failure, over ``horizon_s`` seconds (dt 0.1 s); ``variant``
    one of :data:`EVAL_VARIANTS`."""
    from circumnav_jax.sim.scenario import default_params
    from circumnav_jax.studies import circumnavigation as cn
    from circumnav_jax.experiment.sweep import CircumnavigationArgs

    if name != "circumnavigation":
        raise ValueError(f"unknown tuning scenario {name!r}; available: circumnavigation")
    if variant not in EVAL_VARIANTS:
        raise ValueError(f"unknown evaluation variant {variant!r}; choose from {', '.join(EVAL_VARIANTS)}")
    if n_agents < 2:
        raise ValueError(f"n_agents must be >= 2, got {n_agents}")
    steps = int(round(horizon_s / 0.1))
    if steps < 10 or abs(steps * 0.1 - horizon_s) > 1e-9:
        raise ValueError(f"horizon_s must be a multiple of dt = 0.1 s and at least 1 s, got {horizon_s}")
    params = default_params(dtype)
    sc = dataclasses.replace(cn.default_scenario(n_agents), n_steps=steps, burn_in_s=0.0)
    cl = cn.scenario_params(n_agents, None, params, dtype, n_slots=n_agents)
    if variant == "noise-x2":
        n = params.noise
        params = params._replace(noise=n._replace(uwb_sigma=n.uwb_sigma * 2, vio_sigma=n.vio_sigma * 2))
        cl = cl._replace(stereo=cl.stereo._replace(sigma0=cl.stereo.sigma0 * 2, k_range=cl.stereo.k_range * 2))
    elif variant == "failure":
        fail = np.array(cl.fail_time, copy=True)
        fail[1] = 0.5 * horizon_s
        cl = cl._replace(fail_time=fail.astype(dtype))
    elif variant == "packet-loss":
        cl = cl._replace(comm=cl.comm._replace(loss=np.asarray(0.3, dtype)))
    return Problem(f"{name}/{variant}", sc, CircumnavigationArgs(params, cl))


# ---- the objective --------------------------------------------------------------------------

def _spacing_sq(rx, ry, live):
    """mean over the gaps between angularly adjacent live agents of (gap - 2 pi / N)^2 (rad^2),
    from the agents' positions relative to the target (rx, ry: (N,) + batch) and liveness.

    The angles are sorted by an odd-even transposition network of min/max (the agent count
    is static): the same sorted values as ``jnp.sort``, in elementwise operations that stay
    vectorised over the trials and differentiate without gathers."""
    n_all = rx.shape[0]
    ang = jnp.arctan2(ry, rx)
    ang = jnp.where(ang < 0, ang + 2 * jnp.pi, ang)  # [0, 2 pi); the dead sort last
    a = [jnp.where(live[i], ang[i], 1e3 + i) for i in range(n_all)]
    for r in range(n_all):
        for i in range(r % 2, n_all - 1, 2):
            a[i], a[i + 1] = jnp.minimum(a[i], a[i + 1]), jnp.maximum(a[i], a[i + 1])
    n = jnp.sum(live, axis=0)
    nn = jnp.maximum(n, 1)
    total = 0.0
    for i in range(n_all):
        nxt = jnp.where(i + 1 < n, a[(i + 1) % n_all], a[0] + 2 * jnp.pi)
        err = jnp.where(i < n, nxt - a[i] - 2 * jnp.pi / nn, 0.0)
        total = total + err * err
    return total / nn


TERMS = ("radius", "spacing", "target", "effort")


def objective_reduce(rho, dtype):
    """(acc0, update) for :func:`simulate_closed_loop`: running sums of the four terms, each
    a mean over the live quadrotors of the step. ``update`` is written on a trailing batch of
    trials (``update.batched``: the loop calls it on the whole batch, not through vmap)."""

    def update(acc, v, k):
        live = v.alive  # (N,) + batch
        w = live.astype(dtype)
        n = jnp.maximum(jnp.sum(w, axis=0), 1.0)
        rx, ry = v.x_quads[:, 0] - v.x_target[0], v.x_quads[:, 1] - v.x_target[1]
        r = jnp.sqrt(rx * rx + ry * ry) - rho
        ex, ey = v.p_i0_hat[:, 0] - rx, v.p_i0_hat[:, 1] - ry
        ux, uy = v.u[:, 0], v.u[:, 1]
        terms = dict(radius=jnp.sum(w * r * r, axis=0) / n, spacing=rho * rho * _spacing_sq(rx, ry, live),
                     target=jnp.sum(w * jnp.where(live, ex * ex + ey * ey, 0.0), axis=0) / n,
                     effort=jnp.sum(w * (ux * ux + uy * uy), axis=0) / n)
        return {t: acc[t] + terms[t] for t in TERMS}

    update.batched = True
    return {t: jnp.zeros((), dtype) for t in TERMS}, update


# ---- the tuner ------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class TuneConfig:
    """Everything that determines a tuning run's numbers (its fingerprint)."""

    names: tuple = ("kp", "kv", "k_rho", "g", "U1", "U2", "a")
    scenario: str = "circumnavigation"
    n_agents: int = 3
    horizon_s: float = 60.0
    steps: int = 200
    trials: int = 64
    seed: int = 0
    optimizer: str = "adam"
    learning_rate: float = 0.05
    clip_norm: float = 1.0
    weights: Weights = Weights()
    sharpness: float = 20.0
    validation_trials: int = 128
    eval_every: int = 20
    patience: int = 4
    test_trials: int = 256
    dtype: str = "float64"
    target_filter: str = "ci_dkf"

    def fingerprint(self) -> str:
        d = dataclasses.asdict(self)
        d["weights"] = list(self.weights)
        return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _optimizer(cfg: TuneConfig):
    import optax

    make = getattr(optax, cfg.optimizer, None)
    if make is None or cfg.optimizer.startswith("_") or not callable(make):
        raise ValueError(f"unknown optax optimizer {cfg.optimizer!r} (e.g. adam, adamw, sgd, rmsprop, lion)")
    if not (cfg.learning_rate > 0):
        raise ValueError(f"learning_rate must be > 0, got {cfg.learning_rate}")
    chain = [make(cfg.learning_rate)]
    if cfg.clip_norm and cfg.clip_norm > 0:
        chain.insert(0, optax.clip_by_global_norm(cfg.clip_norm))
    return optax.chain(*chain)


class Tuner:
    """The compiled loss, gradient and evaluation of one (problem shape, parameter set).

    ``z`` are the unconstrained coordinates of ``names`` (zeros: the problem's own values,
    except for "unit" parameters, where z = logit(v0)). Trials run with the trials as the
    closed loop's fast axis, split over the CPU devices when there are several (shard_map;
    the per-trial numbers do not depend on the split).
    """

    def __init__(self, prob: Problem, names, trials: int, weights: Weights = Weights(), sharpness: float | None = 20.0,
                 remat: bool = True, devices=None, target_filter: str = "ci_dkf"):
        from circumnav_jax.studies.circumnavigation import DKF

        self.problem, self.names, self.trials = prob, canonical_names(names), int(trials)
        self.weights, self.sharpness = Weights(*weights), sharpness
        self.dtype = np.asarray(prob.args.params.filt.q).dtype
        self.base = {n: np.asarray(_get(prob.args, TUNABLE[n].path)) for n in self.names}
        for n in self.names:
            if TUNABLE[n].kind == "unit" and not (0 < float(self.base[n]) < 1):
                raise ValueError(f"{n} = {float(self.base[n])} is outside (0, 1)")
            if TUNABLE[n].kind == "positive" and not (float(self.base[n]) > 0):
                raise ValueError(f"{n} = {float(self.base[n])} must be > 0 to be tuned on a log scale")
        devices = list(devices) if devices is not None else jax.devices()
        self.n_devices = len(devices) if (len(devices) > 1 and self.trials % len(devices) == 0) else 1
        dt = prob.scenario.dt
        if target_filter not in DKF:
            raise ValueError(f"unknown target filter {target_filter!r}; choose from {', '.join(DKF)}")
        dkf = DKF[target_filter](dt)
        sc = prob.scenario
        T = sc.n_steps
        w = jnp.asarray(self.weights, self.dtype)

        def per_trial(z, keys, args, smooth):
            a = self.apply(z, args)
            acc0, upd = objective_reduce(a.cl.control.rho, self.dtype)
            from circumnav_jax.sim.closed_loop import simulate_closed_loop

            acc, _ = simulate_closed_loop(keys, sc, a.params, a.cl, dkf_filter=dkf, reduce=(acc0, upd), remat=remat,
                                          smooth_saturation=self.sharpness if smooth else None)
            terms = jnp.stack([acc[t] for t in TERMS], -1) / T  # (B, 4)
            return terms @ w, terms

        def local_grad(z, keys, args):
            def mean_loss(z):
                loss, terms = per_trial(z, keys, args, True)
                return jnp.mean(loss), (loss, terms)

            (_, aux), g = jax.value_and_grad(mean_loss, has_aux=True)(z)
            if self.n_devices > 1:
                g = jax.lax.pmean(g, "trials")
            return aux, g

        if self.n_devices > 1:
            from jax.sharding import Mesh, PartitionSpec as P

            mesh = Mesh(np.array(devices[:self.n_devices]), ("trials",))

            def fwd(z, k, a, s):
                return jax.shard_map(lambda z, k, a: per_trial(z, k, a, s), mesh=mesh,
                                     in_specs=(P(), P("trials"), P()), out_specs=P("trials"), check_vma=False)(z, k, a)

            grad = jax.shard_map(local_grad, mesh=mesh, in_specs=(P(), P("trials"), P()),
                                 out_specs=((P("trials"), P("trials")), P()), check_vma=False)
        else:
            fwd, grad = per_trial, local_grad
        self._fwd = jax.jit(fwd, static_argnums=3)
        self._grad = jax.jit(grad)

    # coordinates
    def z0(self) -> np.ndarray:
        """The unconstrained coordinates of the problem's own values."""
        out = []
        for n in self.names:
            v = float(self.base[n]) if TUNABLE[n].kind == "unit" else 1.0
            out.append(np.log(v / (1 - v)) if TUNABLE[n].kind == "unit" else 0.0)
        return np.asarray(out, self.dtype)

    def values(self, z) -> dict:
        """{name: value} at z (scales: the factor; others: the parameter)."""
        z = np.asarray(z, np.float64)
        return {n: float(_constrain(TUNABLE[n].kind, z[i], self.base[n], np)) for i, n in enumerate(self.names)}

    def apply(self, z, args):
        """args with the tuned names set from z (traceable)."""
        for i, n in enumerate(self.names):
            t = TUNABLE[n]
            v = _constrain(t.kind, z[i], self.base[n], jnp)
            if t.kind == "scale":
                v = jnp.asarray(_get(args, t.path)) * v
            args = _put(args, t.path, jnp.asarray(v, self.dtype))
        return args

    # evaluation
    def keys(self, key, n: int):
        if n % self.trials:
            raise ValueError(f"the number of trials ({n}) must be a multiple of the tuner's batch ({self.trials})")
        return jax.random.split(key, n)

    def evaluate(self, z, key, n: int, args=None, smooth: bool = False) -> tuple:
        """Per-trial objective (n,) and terms (n, 4) on trials ``split(key, n)`` (exact loss by default)."""
        args = self.problem.args if args is None else args
        ks = self.keys(key, n)
        z = jnp.asarray(z, self.dtype)
        out = [self._fwd(z, ks[i:i + self.trials], args, bool(smooth)) for i in range(0, n, self.trials)]
        loss = np.concatenate([np.asarray(o[0]) for o in out])
        terms = np.concatenate([np.asarray(o[1]) for o in out])
        return loss, terms

    def warm_up(self, z=None):
        """Compile the gradient and both forward evaluations at once, in threads (XLA compiles
        outside the GIL: on 2 cores the forward compiles hide behind the gradient's)."""
        from concurrent.futures import ThreadPoolExecutor

        z = self.z0() if z is None else z
        key = jax.random.PRNGKey(0)
        keys = jax.random.split(key, self.trials)
        jobs = (lambda: self.loss_and_grad(z, keys), lambda: self.evaluate(z, key, self.trials, smooth=True),
                lambda: self.evaluate(z, key, self.trials, smooth=False))
        with ThreadPoolExecutor(len(jobs)) as ex:
            for f in [ex.submit(j) for j in jobs]:
                f.result()

    def loss_and_grad(self, z, keys, args=None):
        """Mean surrogate loss over ``keys`` (the tuner's batch), its gradient in z, per-trial terms."""
        args = self.problem.args if args is None else args
        (loss, terms), g = self._grad(jnp.asarray(z, self.dtype), keys, args)
        return float(np.mean(np.asarray(loss))), np.asarray(g), np.asarray(terms)


def grad_cost(horizon_s: float = 60.0, trials: int = 64, repeats: int = 12, names=TuneConfig.names,
              scenario: str = "circumnavigation", dtype=np.float64) -> dict:
    """The tuner's gradient step against its forward evaluation, in one process.

    ``repeats`` gradient steps (fresh trials each, as in :func:`tune`) alternate with as many
    forward evaluations of ``trials`` trials (the surrogate loss, as in the validation), so
    both see the same machine state; medians. Compiles first (not timed). The ratio is the
    one :func:`tune` reports as ``grad_cost_ratio``, here without the optimiser around it.
    """
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    prob = problem(scenario, horizon_s, dtype=dtype)
    tuner = Tuner(prob, names, trials)
    z = tuner.z0()
    t0 = time.perf_counter()
    tuner.warm_up(z)
    compile_s = time.perf_counter() - t0
    key_fwd = jax.random.PRNGKey(1)
    g_s, f_s = [], []
    for r in range(repeats):
        keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(0), r), trials)
        t0 = time.perf_counter()
        tuner.loss_and_grad(z, keys)
        g_s.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        tuner.evaluate(z, key_fwd, trials, smooth=True)
        f_s.append(time.perf_counter() - t0)
    g, f = float(np.median(g_s)), float(np.median(f_s))
    return {"horizon_s": float(horizon_s), "trials": int(trials), "steps": prob.scenario.n_steps,
            "names": list(tuner.names), "devices": tuner.n_devices, "repeats": int(repeats),
            "grad_step_seconds_median": g, "forward_seconds_median": f, "grad_cost_ratio": g / f,
            "grad_step_seconds": g_s, "forward_seconds": f_s, "compile_seconds": compile_s}


def paired_improvement(j_default, j_tuned, level: float = 0.95) -> dict:
    """Improvement (mean J_default - mean J_tuned) / mean J_default on paired trials, with a
    delta-method CI of the ratio: se = sd(d - R J_default) / (sqrt(n) mean J_default)."""
    from scipy import stats

    a, b = np.asarray(j_default, np.float64), np.asarray(j_tuned, np.float64)
    n = len(a)
    d = a - b
    R = d.mean() / a.mean()
    se = np.std(d - R * a, ddof=1) / (np.sqrt(n) * a.mean())
    zq = stats.norm.ppf(0.5 + level / 2)
    return {"improvement": float(R), "ci": [float(R - zq * se), float(R + zq * se)], "trials": int(n),
            "default": float(a.mean()), "tuned": float(b.mean())}


# ---- the optimiser loop ---------------------------------------------------------------------

def _git_commit() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True,
                              cwd=os.path.dirname(os.path.abspath(__file__))).stdout.strip()
    except Exception:  # not a git checkout
        return None


def _save_checkpoint(path, cfg: TuneConfig, step, z, opt_state, hist, best):
    leaves = jax.tree_util.tree_leaves(opt_state)
    tmp = path + ".tmp.npz"
    np.savez(tmp, fingerprint=cfg.fingerprint(), step=step, z=np.asarray(z),
             best_z=np.asarray(best["z"]), best_val=best["val"], best_step=best["step"], bad=best["bad"],
             hist=json.dumps(hist), n_leaves=len(leaves), **{f"leaf{i}": np.asarray(v) for i, v in enumerate(leaves)})
    os.replace(tmp, path)  # atomic: a crash leaves the previous checkpoint


def _load_checkpoint(path, cfg: TuneConfig, opt_state):
    with np.load(path) as f:
        if str(f["fingerprint"]) != cfg.fingerprint():
            raise ValueError(f"checkpoint {path} belongs to a different tuning configuration "
                             f"(fingerprint {f['fingerprint']} != {cfg.fingerprint()}); delete it or use another --out")
        treedef = jax.tree_util.tree_structure(opt_state)
        old = jax.tree_util.tree_leaves(opt_state)
        leaves = [jnp.asarray(f[f"leaf{i}"], dtype=jnp.asarray(o).dtype) for i, o in enumerate(old)]
        state = jax.tree_util.tree_unflatten(treedef, leaves)
        best = {"z": np.asarray(f["best_z"]), "val": float(f["best_val"]), "step": int(f["best_step"]),
                "bad": int(f["bad"])}
        return int(f["step"]), np.asarray(f["z"]), state, json.loads(str(f["hist"])), best


def tune(cfg: TuneConfig, out: str | None = None, progress: bool | None = None, tuner: Tuner | None = None,
         evaluate_variants: bool = True, stop_after: int | None = None) -> dict:
    """Tune ``cfg.names`` with optax on fresh common random numbers each step.

    Seeds: step t trains on ``split(fold_in(K, t), trials)`` with K = fold_in(PRNGKey(seed), 0);
    validation (early stopping, every ``eval_every`` steps) on a fixed set from fold_in(.., 1);
    the final paired comparison tuned vs default on a separate test set from fold_in(.., 2)
    (and on :data:`EVAL_VARIANTS`), so the reported improvement is not the one that chose
    the stopping point. Early stopping: ``patience`` validations without a 0.1 % improvement.

    ``out``: the tuned-parameter JSON; a checkpoint ``out + '.ckpt.npz'`` is written after
    every validation and a re-run with the same configuration resumes from it (identical
    numbers). ``stop_after``: stop after that many steps as if interrupted (tests).
    Returns the result dict written to ``out``.
    """
    import optax
    from tqdm.auto import tqdm

    t_start = time.perf_counter()
    dtype = np.dtype(cfg.dtype)
    prob = problem(cfg.scenario, cfg.horizon_s, cfg.n_agents, dtype=dtype)
    if tuner is None:
        tuner = Tuner(prob, cfg.names, cfg.trials, cfg.weights, cfg.sharpness, target_filter=cfg.target_filter)
    if cfg.steps < 1 or cfg.eval_every < 1:
        raise ValueError(f"steps and eval_every must be >= 1, got {cfg.steps}, {cfg.eval_every}")
    opt = _optimizer(cfg)
    root = jax.random.PRNGKey(cfg.seed)
    k_train, k_val, k_test = (jax.random.fold_in(root, i) for i in range(3))
    z = tuner.z0()
    z_default = z.copy()
    opt_state = opt.init(jnp.asarray(z))
    hist = {"step": [], "loss": [], "grad_norm": [], "val_step": [], "val_loss": [], "grad_seconds": [],
            "forward_seconds": []}
    best = {"z": z.copy(), "val": float("inf"), "step": 0, "bad": 0}
    start = 0
    ckpt = out + ".ckpt.npz" if out else None
    if ckpt and os.path.exists(ckpt):
        start, z, opt_state, hist, best = _load_checkpoint(ckpt, cfg, opt_state)

    @jax.jit
    def update(z, g, s):
        upd, s = opt.update(g, s, z)
        return optax.apply_updates(z, upd), s

    def validate(step, z):
        t0 = time.perf_counter()
        loss, _ = tuner.evaluate(z, k_val, cfg.validation_trials, smooth=True)
        hist["forward_seconds"].append((time.perf_counter() - t0) / (cfg.validation_trials // cfg.trials))
        v = float(np.mean(loss))
        hist["val_step"].append(step)
        hist["val_loss"].append(v)
        if v < best["val"] * (1 - 1e-3):
            best.update(z=np.asarray(z).copy(), val=v, step=step, bad=0)
        else:
            best["bad"] += 1
        return v

    t0 = time.perf_counter()
    tuner.warm_up(z)
    compile_s = time.perf_counter() - t0
    if start == 0:
        validate(0, z)  # the defaults' validation loss
    stopped_early = False
    bar = tqdm(total=cfg.steps, initial=start, desc="tune", disable=progress is False, leave=False)
    step = start
    for step in range(start + 1, cfg.steps + 1):
        keys = jax.random.split(jax.random.fold_in(k_train, step), cfg.trials)
        t0 = time.perf_counter()
        loss, g, _ = tuner.loss_and_grad(z, keys)
        if not np.all(np.isfinite(g)) or not np.isfinite(loss):
            raise FloatingPointError(f"non-finite loss or gradient at step {step} (loss {loss}, grad {g}); "
                                     f"lower the learning rate or check the parameters {tuner.values(z)}")
        zj, opt_state = update(jnp.asarray(z), jnp.asarray(g), opt_state)
        z = np.asarray(zj)
        hist["grad_seconds"].append(time.perf_counter() - t0)
        hist["step"].append(step)
        hist["loss"].append(loss)
        hist["grad_norm"].append(float(np.linalg.norm(g)))
        bar.update(1)
        bar.set_postfix(loss=f"{loss:.4g}", best_val=f"{best['val']:.4g}")
        if step % cfg.eval_every == 0 or step == cfg.steps:
            validate(step, z)
            if ckpt:
                _save_checkpoint(ckpt, cfg, step, z, opt_state, hist, best)
            if best["bad"] >= cfg.patience:
                stopped_early = True
                break
        if stop_after is not None and step >= start + stop_after:
            bar.close()
            return {"interrupted_at": step}
    bar.close()
    z_best = best["z"]

    # the paired comparison on the test seeds, exact loss (what flies), and the surrogate's gap
    evals = {}
    variants = EVAL_VARIANTS if evaluate_variants else {"held-out": EVAL_VARIANTS["held-out"]}
    for vname in variants:
        vp = problem(cfg.scenario, cfg.horizon_s, cfg.n_agents, variant=vname, dtype=dtype)
        kt = jax.random.fold_in(k_test, list(EVAL_VARIANTS).index(vname))
        jd, td = tuner.evaluate(z_default, kt, cfg.test_trials, args=vp.args)
        jt, tt = tuner.evaluate(z_best, kt, cfg.test_trials, args=vp.args)
        e = paired_improvement(jd, jt)
        e["terms_default"] = dict(zip(TERMS, map(float, td.mean(0))))
        e["terms_tuned"] = dict(zip(TERMS, map(float, tt.mean(0))))
        if vname == "held-out":
            sd, _ = tuner.evaluate(z_default, kt, cfg.test_trials, args=vp.args, smooth=True)
            st, _ = tuner.evaluate(z_best, kt, cfg.test_trials, args=vp.args, smooth=True)
            e["surrogate_default"], e["surrogate_tuned"] = float(np.mean(sd)), float(np.mean(st))
            e["surrogate_gap"] = [float(np.mean(sd) / np.mean(jd) - 1), float(np.mean(st) / np.mean(jt) - 1)]
        evals[vname] = e
    grad_s = float(np.median(hist["grad_seconds"])) if hist["grad_seconds"] else float("nan")
    fwd_s = float(np.median(hist["forward_seconds"])) if hist["forward_seconds"] else float("nan")
    h = evals["held-out"]
    result = {
        "format": "circumnav-tuned/1",
        "values": tuner.values(z_best),
        "default_values": tuner.values(z_default),
        "arrays": _arrays(tuner.apply(jnp.asarray(z_best), prob.args)),
        "heldout_improvement": h["improvement"], "heldout_improvement_ci": h["ci"],
        "evaluation": evals,
        "seconds": time.perf_counter() - t_start,
        "grad_cost_ratio": grad_s / fwd_s,
        "grad_step_seconds_median": grad_s, "forward_seconds_median": fwd_s, "compile_seconds": compile_s,
        "best_step": best["step"], "steps_run": step, "stopped_early": stopped_early, "resumed_from": start,
        "loss_curve": {k: hist[k] for k in ("step", "loss", "grad_norm", "val_step", "val_loss")},
        "config": {**dataclasses.asdict(cfg), "weights": dict(cfg.weights._asdict())},
        "provenance": _provenance(cfg, tuner),
    }
    if out:
        tmp = out + ".tmp"
        with open(tmp, "w") as fh:
            json.dump(result, fh, indent=2, default=float)
        os.replace(tmp, out)
    return result


def _arrays(args) -> dict:
    """The full tuned arrays the onboard export and the studies read: control gains, the
    relative filters' and the DKF's parameters."""
    cl, p = args.cl, args.params
    return {"control": {k: np.asarray(v).tolist() for k, v in cl.control._asdict().items()},
            "filt": {k: np.asarray(v).tolist() for k, v in p.filt._asdict().items()},
            "dkf": {k: np.asarray(v).tolist() for k, v in cl.dkf._asdict().items()}}


def _provenance(cfg: TuneConfig, tuner: Tuner) -> dict:
    from importlib.metadata import PackageNotFoundError, version

    try:
        pkg = version("circumnav-jax")
    except PackageNotFoundError:
        pkg = None
    return {"scenario": cfg.scenario, "n_agents": cfg.n_agents, "horizon_s": cfg.horizon_s,
            "seeds": {"root": cfg.seed, "train": "fold_in(PRNGKey(seed), 0), then fold_in(step)",
                      "validation": "fold_in(PRNGKey(seed), 1)", "test": "fold_in(PRNGKey(seed), 2), then variant index"},
            "fingerprint": cfg.fingerprint(), "package_version": pkg, "git_commit": _git_commit(),
            "jax_version": jax.__version__, "x64": bool(jax.config.jax_enable_x64), "dtype": cfg.dtype,
            "devices": tuner.n_devices, "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


# ---- using a tuned file -----------------------------------------------------------------------

def load_tuned(path: str) -> dict:
    """A tuned-parameter file, checked: format, known names, finite values within their constraints."""
    try:
        with open(path) as fh:
            d = json.load(fh)
    except FileNotFoundError:
        raise FileNotFoundError(f"tuned-parameter file {path!r} not found") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"tuned-parameter file {path!r} is not valid JSON: {e}") from None
    if not isinstance(d, dict) or d.get("format") != "circumnav-tuned/1" or not isinstance(d.get("values"), dict):
        raise ValueError(f"{path!r} is not a circumnav tuned-parameter file (format circumnav-tuned/1 with 'values')")
    for n, v in d["values"].items():
        if n not in TUNABLE:
            raise ValueError(f"{path!r}: unknown tuned parameter {n!r}")
        if not isinstance(v, (int, float)) or not np.isfinite(v) or v <= 0 or (TUNABLE[n].kind == "unit" and v >= 1):
            raise ValueError(f"{path!r}: {n} = {v!r} is not a valid value ({TUNABLE[n].doc})")
    return d


def apply_tuned(tuned: dict, params, cl=None):
    """(params, cl) with the tuned values of ``tuned`` (from :func:`load_tuned`) applied:
    gains and DKF values into ``cl`` (skipped when cl is None), filter values into params;
    scale factors multiply the given arrays."""
    from circumnav_jax.experiment.sweep import CircumnavigationArgs

    args = CircumnavigationArgs(params, cl)
    for n, v in tuned["values"].items():
        t = TUNABLE[n]
        if t.path[0] == "cl" and cl is None:
            continue
        old = np.asarray(_get(args, t.path))
        new = old * v if t.kind == "scale" else np.full_like(old, v)
        args = _put(args, t.path, new.astype(old.dtype))
    return args.params, args.cl


def grid_search(tuner: Tuner, key, n: int, axes: dict, smooth: bool = True) -> dict:
    """The objective on a dense grid of two tuned parameters' z offsets ``axes`` {name: zs}
    (the others at z0), on the fixed trials split(key, n): {"grid": (G1, G2), "best": .., "best_z": ..}."""
    (n1, z1), (n2, z2) = axes.items()
    i1, i2 = tuner.names.index(n1), tuner.names.index(n2)
    grid = np.zeros((len(z1), len(z2)))
    base = tuner.z0()
    for a, u in enumerate(z1):
        for b, v in enumerate(z2):
            z = base.copy()
            z[i1], z[i2] = base[i1] + u, base[i2] + v
            grid[a, b] = float(np.mean(tuner.evaluate(z, key, n, smooth=smooth)[0]))
    a, b = np.unravel_index(np.argmin(grid), grid.shape)
    zb = base.copy()
    zb[i1], zb[i2] = base[i1] + z1[a], base[i2] + z2[b]
    return {"grid": grid, "best": float(grid[a, b]), "best_z": zb}


def gradient_check(tuner: Tuner, z, key, h: float = 1e-5) -> dict:
    """Reverse-mode gradient of the (surrogate) mean loss on trials split(key, tuner.trials)
    against central finite differences in z: {name: (ad, fd, relative error)}."""
    keys = jax.random.split(key, tuner.trials)
    _, g, _ = tuner.loss_and_grad(z, keys)
    out = {}
    for i, n in enumerate(tuner.names):
        e = np.zeros_like(np.asarray(z, np.float64))
        e[i] = h
        lp = float(np.mean(tuner.evaluate(np.asarray(z) + e, key, tuner.trials, smooth=True)[0]))
        lm = float(np.mean(tuner.evaluate(np.asarray(z) - e, key, tuner.trials, smooth=True)[0]))
        fd = (lp - lm) / (2 * h)
        out[n] = (float(g[i]), fd, abs(float(g[i]) - fd) / max(abs(fd), 1e-300))
    return out



def minimise(tuner: Tuner, key, steps: int, free=None, optimizer: str = "adam", learning_rate: float = 0.1,
             z=None) -> tuple:
    """Minimise the surrogate mean loss on the FIXED trials split(key, tuner.trials) (a
    deterministic objective, for comparison with :func:`grid_search` on the same trials),
    moving only the names in ``free`` (default all). Returns (z, losses)."""
    import optax

    opt = _optimizer(TuneConfig(optimizer=optimizer, learning_rate=learning_rate, clip_norm=0.0))
    keys = jax.random.split(key, tuner.trials)
    z = tuner.z0() if z is None else np.asarray(z, tuner.dtype)
    mask = np.array([free is None or n in free for n in tuner.names], tuner.dtype)
    state = opt.init(jnp.asarray(z))
    losses = []
    for _ in range(steps):
        loss, g, _ = tuner.loss_and_grad(z, keys)
        losses.append(loss)
        upd, state = opt.update(jnp.asarray(g * mask), state, jnp.asarray(z))
        z = np.asarray(optax.apply_updates(jnp.asarray(z), upd))
    losses.append(tuner.loss_and_grad(z, keys)[0])
    return z, losses
