"""The neighbour link of a flying runtime under bad packets at a high rate (``circumnav
faults``, section ``packets``).

Two runtimes fly two test vehicles (:mod:`._flight`: the ``circumnav sitl`` set-up, HMAC on);
agent 1's packets to agent 0 pass a relay that forwards each at once and lets the attacker
(:class:`._attacker.Attacker`) hear them, as anyone on the Wi-Fi does. During the flood
window the attacker sends ``rate`` bad packets a second to agent 0's link port, of eight kinds
drawn uniformly from a seeded Generator (forged, replayed, duplicated, reordered, truncated,
oversized, tampered, garbage). In the middle of the flood the relay cuts agent 1's link for
``outage_s`` (longer than the link's 1 s timeout), so that agent 1 is dropped and comes back
while old packets of it are being replayed: a sender that was dropped may restart its seq,
and no replayed packet may pass through that door.

What agent 0 accepted is read from its own side: its link keeps a record of every accepted
packet (``record_accepted``: sender, seq, timestamp, receive time, SHA-256 prefix) in its
statistics. A genuine packet is one the relay forwarded; an accepted packet is good the first
time a genuine packet's digest is accepted and bad otherwise (an unknown digest: a forgery got
in; a digest accepted twice: a replay got in). A shadow link (the same
:class:`circumnav_onboard.link.NeighbourLink`, same key and timeouts) fed the same genuine and
bad packets in the same order gives each kind's drop reasons. Deadlines from agent 0's flight
log: a tick misses its deadline when its records (written after its setpoint) are written
after the next tick's deadline, or when it is skipped.
"""

from __future__ import annotations

import os
import socket
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from ._attacker import EXPECTED, KINDS, Attacker, digest
from ._flight import Flight, tick_table

__all__ = ["run_packet_faults", "figure", "classify_accepted"]

DT = 0.1


def _udp_rcvbuf_errors() -> int | None:
    """The host's UDP RcvbufErrors (datagrams the kernel dropped on a full socket buffer;
    every process of the host counts)."""
    try:
        lines = [ln.split() for ln in Path("/proc/net/snmp").read_text().splitlines() if ln.startswith("Udp:")]
        return int(lines[1][lines[0].index("RcvbufErrors")])
    except (OSError, ValueError, IndexError):
        return None


class _Flood:
    """The network thread: it forwards agent 1's packets (pumping the relay) all along and
    sends ``rate`` bad packets a second to ``dest`` in [t_from, t_to), at SCHED_FIFO when the
    system allows it (as the runtimes run), so that the relay does not add a delay of its own;
    one thread, so the relay never waits for the attacker's lock of the interpreter."""

    def __init__(self, attacker, relay, dest, shadow, lock, rng, rate, t_from, t_to):
        self.a, self.relay, self.dest, self.shadow, self.lock, self.rng = attacker, relay, dest, shadow, lock, rng
        self.rate, self.t_from, self.t_to = float(rate), float(t_from), float(t_to)
        self.sent = Counter()
        self.bytes = 0
        self.reasons = {k: Counter() for k in KINDS}
        self.send_errors = 0
        self.times: list[float] = []
        self.scheduler = "SCHED_OTHER"
        self.stop = threading.Event()
        self.th = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))  # this thread only
            self.scheduler = "SCHED_FIFO 10"
        except (AttributeError, OSError):
            pass
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
        n = 0
        try:
            while not self.stop.is_set():
                now = time.time()
                due = int(self.rate * (now - self.t_from)) - n if self.t_from <= now < self.t_to else 0
                self.relay.pump(0.0 if due > 0 else 0.002)
                for _ in range(min(due, 8)):  # a few at a time, the relay pumped in between
                    self._one(sock)
                    n += 1
        finally:
            sock.close()

    def _one(self, sock):
        kind = KINDS[int(self.rng.integers(0, len(KINDS)))]
        with self.lock:
            pkt = self.a.make(kind, time.time())
        try:
            sock.sendto(pkt, self.dest)
        except OSError:
            self.send_errors += 1
            return
        t = time.time()
        with self.lock:
            before = Counter(self.shadow.dropped_counts)
            ok = self.shadow.handle_packet(pkt, t) is not None
            diff = Counter(self.shadow.dropped_counts) - before
        self.reasons[kind]["ACCEPTED" if ok else next(iter(diff), "?")] += 1
        self.sent[kind] += 1
        self.bytes += len(pkt)
        self.times.append(t)


def run_packet_faults(out_dir, *, seed: int = 0, quick: bool = False, rate: float = 800.0) -> dict:
    """Fly two runtimes, flood agent 0's neighbour link with bad packets, count what got in.

    Quick: 14 s of formation flight with 10 s of flood; else 50 s with 40 s of flood. Returns
    (JSON): ``packets_sent_bad``, ``bad_by_kind``, ``packets_accepted_bad`` (0 for a correct
    link), ``accepted_bad_unknown``/``accepted_bad_repeat`` (its two causes),
    ``packets_sent_good`` and ``packets_accepted_good`` (agent 1's genuine packets to agent 0
    in the flood), ``neighbour_live_fraction`` (flood ticks whose update had agent 1's
    message, outside the outage), ``deadline_misses`` and ``steps`` (ticks in the flood),
    ``deadline_misses_outside_flood``, ``overruns_total``, the link's ``link_dropped`` reasons,
    the shadow link's ``reasons_by_kind``, ``unexpected_reasons`` (a kind dropped for a reason
    not in :data:`._attacker.EXPECTED`), ``runtime_crashed``, the rate achieved, per-tick
    series for the figure, and ``seconds``."""
    from circumnav_onboard import link as L
    from circumnav_onboard.runtime import link_schema

    t_start = time.perf_counter()
    out = Path(out_dir)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 23, 1]))
    duration, flood = (14.0, (2.0, 12.0)) if quick else (50.0, (5.0, 45.0))
    outage_s = 1.6
    outage = (0.5 * (flood[0] + flood[1]) - 0.5 * outage_s, 0.5 * (flood[0] + flood[1]) + 0.5 * outage_s)
    fl = Flight(out, n_agents=2, duration_s=duration, seed=seed, relay_from=(1,), relay_threaded=False,
                agent_cfg={0: {"link": {"record_accepted": 1_000_000}}})
    lock = threading.Lock()
    try:
        t0 = fl.start()
        schema = link_schema(fl.manifest)
        timeout_s = float(fl.manifest.get("neighbour_timeout_s", 1.0))
        shadow = L.NeighbourLink(0, schema, bind=("127.0.0.1", 0), key=fl.key, max_age_s=0.3, timeout_s=timeout_s)
        attacker = Attacker(schema, rng)
        relay = fl.relays[1]
        genuine: dict[str, float] = {}

        def on_packet(t, data, forwarded):
            if not forwarded:
                return
            with lock:
                genuine[digest(data)] = t
                attacker.observe(t, data)
                shadow.handle_packet(data, t)

        relay.on_packet = on_packet
        relay.cut_window = (t0 + outage[0], t0 + outage[1])
        flood_th = _Flood(attacker, relay, ("127.0.0.1", fl.lnk[0]), shadow, lock, rng, rate, t0 + flood[0],
                          t0 + flood[1])
        rcv0 = _udp_rcvbuf_errors()
        flood_th.th.start()
        try:
            res = fl.finish()
        finally:
            flood_th.stop.set()
            flood_th.th.join(5.0)
        rcv1 = _udp_rcvbuf_errors()
        shadow.close()
    finally:
        fl.close()
    st = res["stats"].get(0)
    if st is None:
        raise RuntimeError(f"agent 0 wrote no statistics (exit {res['returncodes'].get(0)}); see {out}")
    # -- what agent 0 accepted ---------------------------------------------------------------
    bad_unknown, bad_repeat, good_flood = classify_accepted(st.get("link_accepted_record", []), genuine,
                                                            (t0 + flood[0], t0 + flood[1]))
    sent_good_flood = sum(1 for t, _, fwd in relay.heard if fwd and t0 + flood[0] <= t < t0 + flood[1])
    # -- the ticks ---------------------------------------------------------------------------
    tt = tick_table(fl.logs[0], t0, DT)
    k, t_k, done = tt["k"], tt["t"], tt["done_ms"]
    rx = np.array([r[0] for r in tt["received"]], bool) if len(k) else np.zeros(0, bool)
    in_flood = (t_k >= flood[0]) & (t_k < flood[1])
    in_outage = (t_k >= outage[0]) & (t_k < outage[1] + 0.3)
    late = done > DT * 1e3

    def skipped(lo, hi):
        want = set(range(int(np.ceil(lo / DT)), int(np.ceil(hi / DT))))
        return len(want - set(k.tolist()))

    ticks_total = int(round(duration / DT))
    misses_flood = int(np.sum(late & in_flood)) + skipped(*flood)
    misses_out = int(np.sum(late & ~in_flood)) + skipped(0.0, flood[0]) + skipped(flood[1], duration)
    unexpected = {kd: {r: n for r, n in c.items() if r not in EXPECTED[kd] and r != "ACCEPTED"}
                  for kd, c in flood_th.reasons.items()}
    sent_bad = int(sum(flood_th.sent.values()))
    span = (max(flood_th.times) - min(flood_th.times)) if len(flood_th.times) > 1 else float("nan")
    result = {
        "packets_sent_bad": sent_bad,
        "bad_by_kind": {kd: int(flood_th.sent[kd]) for kd in KINDS},
        "packets_accepted_bad": int(bad_unknown + bad_repeat),
        "accepted_bad_unknown": int(bad_unknown), "accepted_bad_repeat": int(bad_repeat),
        "packets_sent_good": int(sent_good_flood), "packets_accepted_good": int(good_flood),
        "good_accepted_fraction": float(good_flood / sent_good_flood) if sent_good_flood else float("nan"),
        "neighbour_live_fraction": float(np.mean(rx[in_flood & ~in_outage])) if np.any(in_flood & ~in_outage)
        else float("nan"),
        "neighbour_live_fraction_with_outage": float(np.mean(rx[in_flood])) if np.any(in_flood) else float("nan"),
        "neighbour_live_fraction_outside_flood": float(np.mean(rx[~in_flood])) if np.any(~in_flood)
        else float("nan"),
        "deadline_misses": misses_flood, "steps": int(np.sum(in_flood)),
        "deadline_misses_outside_flood": misses_out, "steps_outside_flood": int(np.sum(~in_flood)),
        "ticks_expected": ticks_total, "overruns_total": int(st["overruns"]), "ticks_total": int(st["ticks"]),
        "done_after_deadline_ms": {"p50": _pct(done[in_flood], 50), "p99": _pct(done[in_flood], 99),
                                   "max": float(done[in_flood].max()) if np.any(in_flood) else float("nan"),
                                   "p99_outside_flood": _pct(done[~in_flood], 99)},
        "step_latency_ms": st["step_latency_ms"], "jitter_ms": st["jitter_ms"],
        "link_accepted": int(st["link_accepted"]), "link_dropped": {r: int(n) for r, n in st["link_dropped"].items()},
        "link_dropped_total": int(sum(st["link_dropped"].values())),
        "reasons_by_kind": {kd: dict(c) for kd, c in flood_th.reasons.items()},
        "shadow_accepted_bad": int(sum(c.get("ACCEPTED", 0) for c in flood_th.reasons.values())),
        "unexpected_reasons": {kd: v for kd, v in unexpected.items() if v},
        "rate_per_s": float(sent_bad / span) if span == span and span > 0 else float("nan"),
        "bad_bytes": int(flood_th.bytes), "send_errors": int(flood_th.send_errors),
        "flood_s": [flood[0], flood[1]], "outage_s": [outage[0], outage[1]], "duration_s": duration,
        "relay": {"forwarded": relay.forwarded, "cut": relay.cut, "scheduler": flood_th.scheduler},
        "udp_rcvbuf_errors_host": None if rcv0 is None or rcv1 is None else int(rcv1 - rcv0),
        "runtime_crashed": bool(res["returncodes"].get(0) != 0 or st.get("stop_reason") != "SIGTERM"),
        "returncodes": {str(i): c for i, c in res["returncodes"].items()},
        "messages_late": int(st["counts"].get("messages_late", 0)),
        "events": [e["event"] for e in st["events"]],
        "series": {"t": [float(x) for x in t_k], "done_ms": [float(x) for x in done],
                   "received": [bool(x) for x in rx]},
        "seed": int(seed), "quick": bool(quick), "seconds": time.perf_counter() - t_start,
    }
    return result


def classify_accepted(record, genuine, window=(-np.inf, np.inf)) -> tuple[int, int, int]:
    """(unknown, repeated, good in window) of a link's ``accepted_record`` rows (sender, seq,
    timestamp, receive time, digest) against the digests of the genuine packets sent: an
    unknown digest is a packet no sender sent (a forgery got in), a digest accepted again is
    a replay that got in, the first acceptance of a genuine digest is good (counted when
    received within ``window``)."""
    seen: set[str] = set()
    unknown = repeat = good = 0
    for _sender, _seq, _ts, t_rx, dg in record:
        if dg not in genuine:
            unknown += 1
        elif dg in seen:
            repeat += 1
        else:
            seen.add(dg)
            good += int(window[0] <= t_rx < window[1])
    return unknown, repeat, good


def _pct(x, q):
    x = np.asarray(x, float)
    return float(np.percentile(x, q)) if x.size else float("nan")


def figure(result: dict) -> Figure:
    """Left: bad packets sent per kind and how the link dropped them (the shadow link's
    reasons), with what the runtime accepted; right: each tick's completion after its deadline
    t_k against time, the flood and the outage shaded, the 100 ms deadline drawn."""
    fig = Figure(figsize=(12, 4.5), layout="constrained")
    ax, bx = fig.subplots(1, 2, width_ratios=[1, 1.4])
    kinds = list(result["bad_by_kind"])
    reasons = sorted({r for c in result["reasons_by_kind"].values() for r in c})
    bottom = np.zeros(len(kinds))
    cmap = __import__("matplotlib").colormaps["tab20"]
    for i, r in enumerate(reasons):
        v = np.array([result["reasons_by_kind"].get(kd, {}).get(r, 0) for kd in kinds], float)
        ax.bar(kinds, v, bottom=bottom, color="red" if r == "ACCEPTED" else cmap(i % 20), label=r)
        bottom += v
    ax.set_ylabel("bad packets sent (stacked by the link's drop reason)")
    ax.set_title(f"{result['packets_sent_bad']} bad packets at {result['rate_per_s']:.0f}/s: "
                 f"{result['packets_accepted_bad']} accepted")
    ax.tick_params(axis="x", rotation=45)
    ax.set_ylim(0, 1.45 * max(list(result["bad_by_kind"].values()) + [1]))
    ax.legend(fontsize=7, ncol=3, loc="upper center")
    s = result["series"]
    t, d = np.asarray(s["t"]), np.asarray(s["done_ms"])
    rx = np.asarray(s["received"], bool)
    bx.axvspan(*result["flood_s"], color="orange", alpha=0.15, label="flood")
    bx.axvspan(*result["outage_s"], color="grey", alpha=0.3, label="agent 1 link cut")
    bx.plot(t, d, ".", ms=3, label="tick done (records written after the setpoint)")
    if len(t) and np.any(~rx):
        bx.plot(t[~rx], d[~rx], "x", color="purple", ms=4, label="no message from agent 1")
    bx.axhline(DT * 1e3, color="red", lw=1, label="deadline (next tick)")
    bx.set_yscale("log")
    bx.set_ylim(max(0.5, float(np.nanmin(d)) / 2) if len(d) else 0.5, 3000)
    bx.set_xlabel("t - t0 (s)")
    bx.set_ylabel("completion after the tick's deadline t_k (ms)")
    bx.set_title(f"agent 0: {result['steps']} ticks in the flood, {result['deadline_misses']} missed; "
                 f"{result['packets_accepted_good']}/{result['packets_sent_good']} genuine accepted")
    bx.legend(fontsize=7, loc="upper left")
    return fig
