"""The packet fault section's pieces, deterministic (no flight): the attacker's packets against
the runtime's neighbour link on a fake clock, replays across a sender's timeout, the link's
accepted-packet record and the section's accounting of what got in.

The live flight itself (:func:`circumnav_jax.faults.packets.run_packet_faults`) runs in
``circumnav faults``; here the same link code meets the same attacker, faster than real time.
"""

import os
import sys

_ONBOARD = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), "onboard")
if _ONBOARD not in sys.path:
    sys.path.insert(0, _ONBOARD)  # the main test environment does not install circumnav-onboard

from collections import Counter  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from circumnav_jax.faults._attacker import EXPECTED, KINDS, Attacker, digest  # noqa: E402
from circumnav_jax.faults.packets import classify_accepted, figure  # noqa: E402
from circumnav_onboard import link as L  # noqa: E402

KEY = b"k" * 32
SCHEMA = L.Schema([("step", ()), ("msg_f64", (12,)), ("finite", (12,)), ("msg_i32", (3,))])


def _fields(k):
    return {"step": float(k), "msg_f64": np.arange(12.0) + k, "finite": np.ones(12), "msg_i32": np.zeros(3)}


def _links(max_age_s=0.3, timeout_s=1.0):
    rx = L.NeighbourLink(0, SCHEMA, bind=("127.0.0.1", 0), key=KEY, max_age_s=max_age_s, timeout_s=timeout_s,
                         record_accepted=100_000)
    tx = L.NeighbourLink(1, SCHEMA, bind=("127.0.0.1", 0), key=KEY)
    return rx, tx


def _campaign(seed, outage=(6.0, 7.6), rate=600, seconds=12.0):
    """Agent 1 sends a tick every 0.1 s (silent in ``outage``); ``rate`` bad packets a second
    arrive in between. Returns (receiver, sent bad by kind, reasons by kind, genuine digests)."""
    rng = np.random.default_rng(seed)
    rx, tx = _links()
    att = Attacker(SCHEMA, rng)
    sent, reasons, genuine = Counter(), {k: Counter() for k in KINDS}, {}
    t, k = 100.0, 0
    per_tick = int(rate * 0.1)
    try:
        while t < 100.0 + seconds:
            if not outage[0] <= t - 100.0 < outage[1]:
                pkt = tx.send(_fields(k), now=t)  # its peers list is empty: nothing goes out
                genuine[digest(pkt)] = t
                assert rx.handle_packet(pkt, now=t + 0.002) is not None
                att.observe(t + 0.002, pkt)
            k += 1
            for j in range(per_tick):
                now = t + 0.003 + j * (0.097 / per_tick)
                kind = KINDS[int(rng.integers(0, len(KINDS)))]
                pkt = att.make(kind, now)
                before = Counter(rx.dropped_counts)
                ok = rx.handle_packet(pkt, now=now) is not None
                reasons[kind]["ACCEPTED" if ok else next(iter(Counter(rx.dropped_counts) - before))] += 1
                sent[kind] += 1
            t = round(t + 0.1, 9)
    finally:
        rx.close()
        tx.close()
    return rx, sent, reasons, genuine


def test_flood_of_every_kind_is_rejected_and_genuine_packets_pass():
    rx, sent, reasons, genuine = _campaign(seed=3)
    assert set(sent) == set(KINDS) and min(sent.values()) > 500
    assert all(c["ACCEPTED"] == 0 for c in reasons.values()), reasons
    for kind, c in reasons.items():  # each dropped for a reason that fits what it is
        assert set(c) - {"ACCEPTED"} <= EXPECTED[kind], (kind, c)
    # replays straddled agent 1's outage (longer than the timeout): old packets came back as late
    assert reasons["replayed"]["late"] > 0 and reasons["replayed"]["out_of_order"] > 0
    assert rx.accepted == len(genuine) and sum(rx.dropped_counts.values()) == sum(sent.values())
    unknown, repeat, good = classify_accepted(rx.accepted_record, genuine)
    assert (unknown, repeat, good) == (0, 0, len(genuine))


def test_a_replay_after_the_senders_timeout_is_rejected_whatever_max_age():
    """A dropped sender may restart its seq (a reboot), but an old packet of it must not pass
    that door: with max_age_s above timeout_s the age check alone no longer stops it."""
    rx, tx = _links(max_age_s=5.0, timeout_s=1.0)
    try:
        old = tx.send(_fields(0), now=10.0)
        newer = tx.send(_fields(1), now=10.1)
        assert rx.handle_packet(old, now=10.0) is not None and rx.handle_packet(newer, now=10.1) is not None
        assert rx.handle_packet(old, now=10.2) is None and rx.dropped_counts["out_of_order"] == 1  # live sender
        assert rx.live_neighbours(now=12.0) == []  # silent for 1.9 s: dropped
        assert rx.handle_packet(old, now=12.0) is None  # replayed after the timeout, 2 s old < max_age_s
        assert rx.handle_packet(newer, now=12.0) is None and rx.dropped_counts["duplicate"] == 1
        assert rx.dropped_counts["out_of_order"] == 2 and rx.accepted == 2
        rebooted = L.NeighbourLink(1, SCHEMA, bind=("127.0.0.1", 0), key=KEY)  # seq from 0 again, a newer clock
        try:
            assert rx.handle_packet(rebooted.send(_fields(0), now=12.1), now=12.1) is not None
        finally:
            rebooted.close()
        assert rx.live_neighbours(now=12.1) == [1] and rx.latest(1).seq == 0
    finally:
        rx.close()
        tx.close()


def test_accepted_record_keeps_what_was_accepted_and_is_bounded():
    rx = L.link_from_config({"own_id": 0, "bind": "127.0.0.1:0", "hmac_key": "x" * 32, "record_accepted": 3},
                            schema=SCHEMA)
    tx = L.NeighbourLink(2, SCHEMA, bind=("127.0.0.1", 0), key="x" * 32)
    try:
        pkts = [tx.send(_fields(k), now=50.0 + 0.1 * k) for k in range(5)]
        for k, p in enumerate(pkts):
            assert rx.handle_packet(p, now=50.0 + 0.1 * k + 0.01) is not None
        rx.handle_packet(pkts[2], now=50.5)  # a replay: not recorded
        assert [r[:2] for r in rx.accepted_record] == [(2, 2), (2, 3), (2, 4)]
        assert [r[4] for r in rx.accepted_record] == [digest(p) for p in pkts[2:]]
        assert rx.accepted_record[-1][3] == pytest.approx(50.41)
    finally:
        rx.close()
        tx.close()
    assert L.NeighbourLink(0, SCHEMA, bind=("127.0.0.1", 0)).accepted_record is None  # off by default


def test_accounting_catches_a_forgery_and_a_replay_that_got_in():
    """The section counts from the receiver's record: it must see a bad acceptance when there
    is one (a receiver without a key accepts an unsigned forgery; a record with a digest twice)."""
    rng = np.random.default_rng(0)
    tx = L.NeighbourLink(1, SCHEMA, bind=("127.0.0.1", 0), key=None)
    rx = L.NeighbourLink(0, SCHEMA, bind=("127.0.0.1", 0), key=None, record_accepted=10)
    att = Attacker(SCHEMA, rng)
    try:
        g = tx.send(_fields(0), now=1.0)
        att.observe(1.0, g)
        assert rx.handle_packet(g, now=1.0) is not None
        forged = next(p for p in (att.make("forged", 1.05) for _ in range(50)) if L.decode(p, SCHEMA)[0] is not None)
        assert rx.handle_packet(forged, now=1.05) is not None  # no key: nothing stops it
        rec = list(rx.accepted_record)
    finally:
        rx.close()
        tx.close()
    genuine = {digest(g): 1.0}
    assert classify_accepted(rec, genuine) == (1, 0, 1)
    assert classify_accepted(rec + [rec[0]], genuine, window=(0.0, 2.0)) == (1, 1, 1)


def test_figure_draws_a_result():
    rx, sent, reasons, genuine = _campaign(seed=1, seconds=2.0, rate=200, outage=(9.0, 9.0))
    r = {"bad_by_kind": dict(sent), "reasons_by_kind": {k: dict(v) for k, v in reasons.items()},
         "packets_sent_bad": sum(sent.values()), "rate_per_s": 200.0, "packets_accepted_bad": 0,
         "series": {"t": [0.0, 0.1, 0.2], "done_ms": [3.0, 40.0, 5.0], "received": [True, False, True]},
         "flood_s": [0.0, 0.2], "outage_s": [0.1, 0.15], "steps": 3, "deadline_misses": 0,
         "packets_accepted_good": 2, "packets_sent_good": 2}
    fig = figure(r)
    assert len(fig.axes) == 2 and len(fig.axes[0].patches) >= len(KINDS)
