"""Export of the per-agent step functions (circumnav_jax.agent.export) and their loading onboard
(onboard/circumnav_onboard/artifacts.py): the exported functions give the library functions'
outputs on a recorded input sequence, altered artifacts are refused."""

import json
import os
import shutil
import subprocess
import sys

_ONBOARD = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), "onboard")
if _ONBOARD not in sys.path:
    sys.path.insert(0, _ONBOARD)  # the main test environment does not install circumnav-onboard

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from circumnav_jax.agent import functions as agent_step  # noqa: E402
from circumnav_jax.sim.closed_loop import default_closed_loop_params  # noqa: E402
from circumnav_jax.agent.export import export_agent  # noqa: E402
from circumnav_jax.sim.scenario import default_params  # noqa: E402
from circumnav_onboard.artifacts import ArtifactError, load_artifacts  # noqa: E402

N = 3


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    d = str(tmp_path_factory.mktemp("artifacts"))
    export_agent(d, N, default_params(), default_closed_loop_params(N))
    return d


def record_sequence(step, n_steps=40, seed=3):
    """Three agents circling a still target, driven by ``step`` (a dict -> dict function
    triple init/predict/update); returns every call's inputs and outputs in order. Noise,
    missing UWB samples, lost packets and an occluded stretch make every branch run."""
    rng = np.random.default_rng(seed)
    lay = agent_step.layout(N, 40)
    nbr = [[j for j in range(N) if j != i] for i in range(N)]
    ang = np.array([0.0, 2.0, 4.0])
    pos = lambda a: 3.0 * np.stack([np.cos(a), np.sin(a)], -1)  # noqa: E731
    p = pos(ang)
    calls = []
    states = []
    for i in range(N):
        d = {"index": np.int32(i), "p_rel.x": np.array([p[i, 0] - p[j, 0] + 0.1 for j in nbr[i]]),
             "p_rel.y": np.array([p[i, 1] - p[j, 1] - 0.1 for j in nbr[i]]), "psi": np.float64(ang[i] + np.pi),
             "q.x": np.float64(p[i, 0]), "q.y": np.float64(p[i, 1]), "R_q.0": np.float64(0.01),
             "R_q.1": np.float64(0.0), "R_q.2": np.float64(0.01)}
        out = step["init"](d)
        calls.append(("init", d, out))
        states.append({k[len("state."):]: v for k, v in out.items()})
    for k in range(n_steps):
        ang_new = ang + 0.02 * (1 + np.arange(N))
        p_new = pos(ang_new)
        a_outs, meas = [], []
        for i in range(N):
            raw = np.full((40, N - 1), np.nan)
            for m, j in enumerate(nbr[i]):
                n_s = 0 if (k == 7 and m == 0) else 20
                raw[:n_s, m] = np.linalg.norm(p_new[i] - p_new[j]) + 0.1 * rng.standard_normal(n_s)
            vis = not (10 <= k < 14 and i == 1)
            ms = {"delta.x": np.float64(p_new[i, 0] - p[i, 0] + 0.01 * rng.standard_normal()),
                  "delta.y": np.float64(p_new[i, 1] - p[i, 1] + 0.01 * rng.standard_normal()),
                  "psi": np.float64(ang[i] + np.pi), "q.x": np.float64(p_new[i, 0] if vis else np.nan),
                  "q.y": np.float64(p_new[i, 1] if vis else np.nan), "R_q.0": np.float64(0.01),
                  "R_q.1": np.float64(0.0), "R_q.2": np.float64(0.01)}
            d = {"state." + n: v for n, v in states[i].items()}
            d.update(index=np.int32(i), uwb_raw=raw, **ms)
            out = step["predict"](d)
            calls.append(("predict", d, out))
            a_outs.append(out)
            meas.append(ms)
        for i in range(N):
            rx = np.array([not (k % 9 == 4 and m == 1) for m in range(N - 1)])
            d = {"state." + n[len("state."):]: v for n, v in a_outs[i].items() if n.startswith("state.")}
            d.update(index=np.int32(i), d=a_outs[i]["d"], **meas[i])
            d["own.f64"], d["own.i32"] = a_outs[i]["msg.f64"], a_outs[i]["msg.i32"]
            d["received"] = rx
            d["inbox.f64"] = np.stack([a_outs[j]["msg.f64"] for j in nbr[i]])
            d["inbox.i32"] = np.stack([a_outs[j]["msg.i32"] for j in nbr[i]])
            out = step["update"](d)
            calls.append(("update", d, out))
            states[i] = {n[len("state."):]: v for n, v in out.items() if n.startswith("state.")}
        ang, p = ang_new, p_new
    assert lay.state  # the layout is what the recorded names come from
    return calls


def test_exported_functions_match_library_functions(exported):
    """1e-12 in float64 (DESIGN: the onboard runtime flies exactly what was analysed). Not bit
    for bit: the exported program is the library function *with the packing* around it, which
    XLA compiles (fuses, contracts) differently from the unpacked function; measured (jax 0.10.2, CPU),
    64 of the 11403 output leaves of this sequence differ (update's commands and the states they
    feed), by at most 2.7e-15 relative. What is bit for bit: the export itself (next test)."""
    art = load_artifacts(exported, expected_agents=N)
    assert art.warm and set(art.warmup_latency_ms) == {"init", "predict", "update", "detect"}
    lib = agent_step.agent_functions(N, default_params(), default_closed_loop_params(N), uwb_samples=40)
    ref = {"init": jax.jit(lib.init), "predict": jax.jit(lib.predict), "update": jax.jit(lib.update)}
    calls = record_sequence({n: getattr(art, n) for n in ("init", "predict", "update")})
    assert len(calls) == N + 40 * 2 * N
    worst = 0.0
    us = []
    for name, d, out in calls:
        r = ref[name](d)
        assert set(r) == set(out)
        for k in out:
            a, b = np.asarray(out[k]), np.asarray(r[k])
            assert a.shape == b.shape and a.dtype == b.dtype, k
            if a.dtype == np.float64:
                fin = np.isfinite(b)
                assert np.array_equal(np.isfinite(a), fin), (name, k)
                worst = max(worst, float(np.max(np.abs(a[fin] - b[fin]) / np.maximum(1.0, np.abs(b[fin])), initial=0)))
            else:
                assert np.array_equal(a, b), (name, k)
        if name == "update":
            us.append(out["u.x"])
    assert worst <= 1e-12
    assert np.all(np.isfinite(us)) and np.std(us) > 0  # the controller did something


def _packed_library_functions(lib):
    """The library's functions wrapped in the packing, as agent.export wraps them before export."""
    from circumnav_jax.agent.packing import pack, packing, unpack

    lay = lib.layout
    st = [("state." + n, s, t) for n, s, t in lay.state]
    sigs = {"init": (lib.init, lay.init_in, st), "predict": (lib.predict, lay.predict_in, lay.predict_out),
            "update": (lib.update, lay.update_in, lay.update_out)}
    out = {}
    for name, (fn, ins, outs) in sigs.items():
        pin, pout = packing(ins), packing(outs)
        out[name] = (jax.jit(lambda f, i, b, fn=fn, pin=pin, pout=pout: pack(fn(unpack((f, i, b), pin)), pout)), pin)
    return out


def test_export_round_trip_is_bit_for_bit(exported, tmp_path):
    """The serialised, deserialised and ahead-of-time compiled function (load_artifacts) gives
    the same bits as the packed library function jitted here, on every call of the recorded
    sequence (float64, int32 and bool vectors; the exported functions are float64 only: export
    refuses to run without x64); and a flight log of those calls replays identical through
    freshly loaded artifacts (replay's own bit-for-bit comparison)."""
    from circumnav_onboard.flightlog import FlightLogWriter
    from circumnav_onboard.replay import replay

    art = load_artifacts(exported, expected_agents=N, warm_up=0)
    lib = agent_step.agent_functions(N, default_params(), default_closed_loop_params(N), uwb_samples=40)
    ref = _packed_library_functions(lib)
    calls = record_sequence({n: getattr(art, n) for n in ("init", "predict", "update")}, n_steps=15)
    log = str(tmp_path / "flight.cnlog")
    with FlightLogWriter(log, {"artifacts": exported, "manifest_sha256": art.manifest_sha256}) as w:
        for k, (name, d, _) in enumerate(calls):
            f = art.functions[name]
            jitted, pin = ref[name]
            assert f.inputs == pin  # the same packing as the export's
            f.set_inputs(d)
            got = [np.asarray(v) for v in f._compiled(*f.in_bufs)]
            want = [np.asarray(v) for v in jitted(*f.in_bufs)]
            for a, b in zip(got, want):
                assert a.dtype == b.dtype
                np.testing.assert_array_equal(a, b)
                assert a.tobytes() == b.tobytes(), (name, k)  # signed zeros and NaN payloads too
            w.write(name, {**{f"in.{t}": v for t, v in zip(("f64", "i32", "bool"), f.in_bufs)},
                           **{f"out.{t}": v for t, v in zip(("f64", "i32", "bool"), got)}}, {"k": k})
    r = replay(log)
    assert r["status"] == "identical" and r["identical"] and sum(r["calls"].values()) == len(calls)


def test_manifest_contents(exported):
    m = json.load(open(os.path.join(exported, "manifest.json")))
    assert m["format"] == "circumnav-export/2" and m["x64"] is True and m["n_agents"] == N
    assert m["jax_version"] == jax.__version__ and len(m["param_hash"]) == 64
    assert m["params"]["cl.control.kp"] == 1.5
    for f in ("init", "predict", "update", "detect"):
        assert len(m["functions"][f]["sha256"]) == 64
    # the state is the same prefix of every function's vectors
    sf = m["state_sizes"]["float64"]
    for f in ("predict", "update"):
        for direction in ("inputs", "outputs"):
            names = [x[0] for x in m["functions"][f][direction]["fields"] if x[1] == "float64" and x[2] < sf]
            assert names and all(n.startswith("state.") for n in names)


def test_tuned_parameters_change_the_hash(tmp_path, exported):
    tuned = {"format": "circumnav-tuned/1", "values": {"kp": 3.0}}
    m = export_agent(str(tmp_path), N, default_params(), default_closed_loop_params(N), tuned=tuned)
    base = json.load(open(os.path.join(exported, "manifest.json")))
    assert m["param_hash"] != base["param_hash"] and m["params"]["cl.control.kp"] == 3.0


def test_altered_artifact_refused(tmp_path, exported):
    d = tmp_path / "a"
    shutil.copytree(exported, d)
    blob = bytearray((d / "update.jaxexport").read_bytes())
    blob[len(blob) // 2] ^= 0x01
    (d / "update.jaxexport").write_bytes(bytes(blob))
    with pytest.raises(ArtifactError, match="sha256.*does not match"):
        load_artifacts(str(d), warm_up=0)


def test_bad_manifests_refused(tmp_path, exported):
    with pytest.raises(ArtifactError, match="no manifest.json"):
        load_artifacts(str(tmp_path), warm_up=0)
    d = tmp_path / "b"
    shutil.copytree(exported, d)
    m = json.load(open(d / "manifest.json"))
    m["x64"] = False
    json.dump(m, open(d / "manifest.json", "w"))
    with pytest.raises(ArtifactError, match="x64"):
        load_artifacts(str(d), warm_up=0)
    with pytest.raises(ArtifactError, match="agents"):
        load_artifacts(exported, expected_agents=5, warm_up=0)
    os.remove(d / "manifest.json")
    shutil.copy(os.path.join(exported, "manifest.json"), d / "manifest.json")
    os.remove(d / "init.jaxexport")
    with pytest.raises(ArtifactError, match="missing"):
        load_artifacts(str(d), warm_up=0)


def test_runtime_loads_without_the_library(exported):
    """The onboard side never imports circumnav_jax (a separate process, onboard/ only on the path)."""
    code = ("import sys; from circumnav_onboard.artifacts import load_artifacts; "
            f"a = load_artifacts({exported!r}, warm_up=2); "
            "assert 'circumnav_jax' not in sys.modules; print('ok', sorted(a.functions))")
    env = dict(os.environ, PYTHONPATH=_ONBOARD)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd="/", timeout=300)
    assert r.returncode == 0, r.stderr
    assert "ok" in r.stdout


def test_exported_detect_matches_the_library_conversion(exported):
    """The exported ``detect`` is detection_input.detection_to_q_i0 (the camera model) plus the
    closed loop's stereo covariance; 1e-12 on random detections and yaws."""
    from circumnav_jax.estimation import detection_input as di

    art = load_artifacts(exported, warm_up=0)
    rng = np.random.default_rng(0)
    sp = default_closed_loop_params(N).stereo
    for _ in range(50):
        u, v, depth, psi = rng.uniform(100, 700), rng.uniform(50, 400), rng.uniform(0.5, 8.0), rng.uniform(-3, 3)
        out = art.detect({"u_px": u, "v_px": v, "depth_m": depth, "psi": psi})
        q = di.detection_to_q_i0(di.Detection(u, v, depth, 0.9, 10.0), psi, 10.0)
        np.testing.assert_allclose([out["q.x"], out["q.y"]], q, rtol=1e-12, atol=1e-12)
        s2 = (float(sp.sigma0) + float(sp.k_range) * float(q @ q)) ** 2
        np.testing.assert_allclose([out["R_q.0"], out["R_q.1"], out["R_q.2"]], [s2, 0.0, s2], rtol=1e-12)


def test_detection_source_over_udp():
    import socket
    import time

    from circumnav_onboard import detection as D

    src = D.DetectionSource(("127.0.0.1", 0), camera_id=0)
    det = D.Detection(400.0, 250.0, 3.0, 0.8, 12.5, 0)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for data in (D.encode_binary(det), D.encode_json(det).encode(), b"garbage", b"{bad json",
                     D.encode_binary(det._replace(camera_id=1))):
            s.sendto(data, src.address)
        got = []
        for _ in range(100):
            got += src.poll()
            if len(got) >= 2 and src.stats.rejected_total >= 3:
                break
            time.sleep(0.01)
    src.close()
    assert got == [det, det]
    assert src.stats.rejected["other_camera"] == 1 and src.stats.rejected_total == 3
    assert D.is_fresh(det, 12.6) and not D.is_fresh(det, 13.0) and not D.is_fresh(det._replace(confidence=0.1), 12.6)
