"""Torn flight logs (circumnav_jax.faults.torn_logs): every complete, undamaged record of a
damaged copy comes back from the onboard reader exactly, and nothing else; and the campaign's
accounting catches a reader that drops or alters records."""

import dataclasses
import json

import numpy as np

from circumnav_jax.faults import torn_logs


def test_torn_copies_lose_no_complete_record(tmp_path):
    r = torn_logs.run_torn_logs(tmp_path, seed=1, tears=36)
    assert r["torn_logs"] == 36 and r["log"]["intact_exact"] and r["log"]["records"] >= 200
    assert r["complete_records_lost"] == 0 and r["partial_records_returned"] == 0 and r["reader_errors"] == 0
    assert r["records_recovered"] == r["records_expected"] > 0
    assert r["records_damaged"] > 0  # the damage did hit records, which the reader dropped
    assert r["truncated_flag_wrong"] == 0
    assert all(m["torn"] == 6 and m["lost"] == 0 for m in r["modes"].values()) and set(r["modes"]) == set(
        torn_logs.MODES)
    # an insertion moves the later records: they come back at their new offsets
    ins = [t for t in r["tears"] if t["mode"] == "insert"]
    assert any(t["recovered"] == t["expected"] > 0 and t["offset"] < r["log"]["bytes"] for t in ins)
    # a cut keeps exactly the records that ended before it
    ends = np.asarray(r["log"]["record_ends"])
    for t in r["tears"]:
        if t["mode"] == "truncate":
            assert t["recovered"] == int(np.sum(ends <= t["offset"]))
    json.dumps(r, allow_nan=False)
    fig = torn_logs.figure(r)
    assert len(fig.axes) == 2


def test_the_accounting_catches_a_lossy_reader(tmp_path, monkeypatch):
    """A reader that drops each copy's last record and returns its first with one array byte
    changed is reported as losing complete records and returning partial ones."""
    import circumnav_onboard.flightlog as fl

    real = fl.read_flight_log

    def lossy(path):
        log = real(path)
        recs = log.records[:-1]
        if recs:
            first = recs[0]
            arrays = {k: v.copy() for k, v in first.arrays.items()}
            name = next((k for k, v in arrays.items() if v.size), None)
            if name is not None:
                arrays[name].view(np.uint8).reshape(-1)[0] ^= 1
            recs[0] = dataclasses.replace(first, arrays=arrays)
        return dataclasses.replace(log, records=recs)

    calls = {"n": 0}

    def patched(path):  # the intact log through the real reader, the torn copies through the lossy one
        calls["n"] += 1
        return real(path) if calls["n"] == 1 else lossy(path)

    monkeypatch.setattr(fl, "read_flight_log", patched)
    r = torn_logs.run_torn_logs(tmp_path, seed=2, tears=12)
    assert r["complete_records_lost"] > 0 and r["partial_records_returned"] > 0
    assert r["records_recovered"] < r["records_expected"]
