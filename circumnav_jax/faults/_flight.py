"""A live flight for the fault sections: onboard runtimes in their own processes flying the
SITL world's test vehicles over loopback UDP, as ``circumnav sitl`` runs them
(:mod:`circumnav_jax.sitl.orchestration`), with the hooks a fault needs: a relay on an
agent's outgoing neighbour link (it forwards every packet, keeps what it heard for an
attacker, as anyone on the Wi-Fi hears it, and can cut the link for a while), a tap that
hears an agent's broadcasts (another peer), per-agent config overrides and a hook called with
a runtime's process id as soon as it is started (e.g. a resource limit set with prlimit).
"""

from __future__ import annotations

import json
import os
import secrets
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

__all__ = ["Flight", "Relay"]


def _env() -> dict:
    """circumnav_onboard importable (installed or this checkout's onboard/), one CPU device."""
    env = dict(os.environ)
    try:
        import circumnav_onboard

        path = os.path.dirname(os.path.dirname(os.path.abspath(circumnav_onboard.__file__)))
    except ImportError:
        path = str(Path(__file__).resolve().parents[2] / "onboard")
    env["PYTHONPATH"] = path + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=1"
    env["JAX_PLATFORMS"] = "cpu"
    env.pop("CUDA_VISIBLE_DEVICES", None)
    return env


def _readline(proc, timeout: float):
    out = {}
    th = threading.Thread(target=lambda: out.setdefault("line", proc.stdout.readline()), daemon=True)
    th.start()
    th.join(timeout)
    return out.get("line")


class Relay:
    """A UDP forwarder in front of one destination: every datagram it receives goes on to
    ``dest`` at once (unless the link is cut: ``cut_window``), and is kept as (receive time,
    bytes, forwarded) in ``heard``; ``on_packet(t, data, forwarded)`` is called with each. With
    ``dest`` None it only listens (a tap). Its own thread (:meth:`start`) or a caller's
    (:meth:`pump`) does the work."""

    def __init__(self, dest: tuple[str, int] | None = None, on_packet=None):
        self.dest = dest
        self.on_packet = on_packet
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.address = self.sock.getsockname()[:2]
        self.heard: list[tuple[float, bytes, bool]] = []
        self.forwarded = 0
        self.cut = 0
        self.cut_window: tuple[float, float] | None = None  # (from, to) wall-clock seconds
        self._stop = threading.Event()
        self._th = None

    def start(self) -> "Relay":
        self._th = threading.Thread(target=self._run, daemon=True)
        self._th.start()
        return self

    def _run(self):
        while not self._stop.is_set():
            self.pump(0.2)

    def pump(self, timeout: float = 0.0) -> int:
        """Forward everything pending (waiting up to ``timeout`` for the first); how many."""
        try:
            r, _, _ = select.select([self.sock], [], [], timeout)
        except (OSError, ValueError):  # closed
            return 0
        n = 0
        while r:
            try:
                data, _ = self.sock.recvfrom(70000)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            t = time.time()
            w = self.cut_window
            fwd = False
            if self.dest is not None:
                if w is not None and w[0] <= t < w[1]:
                    self.cut += 1
                else:
                    try:
                        self.sock.sendto(data, self.dest)
                        self.forwarded += 1
                        fwd = True
                    except OSError:
                        pass
            self.heard.append((t, data, fwd))
            if self.on_packet is not None:
                self.on_packet(t, data, fwd)
            n += 1
        return n

    def close(self):
        self._stop.set()
        if self._th is not None:
            self._th.join(2.0)
        self.sock.close()


class Flight:
    """``n_agents`` runtimes and the world (test vehicles, target, sensors) for ``duration_s``
    from t0 (after a ``preflight_s`` handshake and takeoff), HMAC on, a fresh key.

    Args:
      out_dir: everything goes here (artifacts, configs, logs, stats, world outputs).
      relay_from: agents whose packets to agent 0 go through a :class:`Relay` (``relays[j]``;
        with ``relay_threaded`` False the caller pumps it).
      tap: agents whose broadcasts a listening :class:`Relay` also gets (``taps[i]``).
      agent_cfg: {agent: runtime config keys to override} (e.g. ``log``, ``link`` extras).
      on_spawn: {agent: a function called with that runtime's pid right after it is started
        (it is then still importing and loading, long before it opens its flight log)}.
    """

    def __init__(self, out_dir, *, n_agents: int = 2, duration_s: float = 30.0, seed: int = 0,
                 preflight_s: float = 10.0, relay_from=(), tap=(), agent_cfg: dict | None = None,
                 on_spawn: dict | None = None, linger_s: float = 5.0, relay_threaded: bool = True):
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.n, self.duration_s, self.seed = int(n_agents), float(duration_s), int(seed)
        self.preflight_s, self.linger_s = float(preflight_s), float(linger_s)
        self.relay_from, self.tap, self.relay_threaded = tuple(relay_from), tuple(tap), bool(relay_threaded)
        self.agent_cfg, self.on_spawn = dict(agent_cfg or {}), dict(on_spawn or {})
        self.key = secrets.token_hex(32)
        self.procs: list[subprocess.Popen] = []
        self.world = None
        self.relays: dict[int, Relay] = {}
        self.taps: dict[int, Relay] = {}
        self.t0 = None
        self.manifest = None

    # -- set-up ------------------------------------------------------------------------------
    def export(self) -> dict:
        """Export the agents' artifacts (once) into out_dir/artifacts; the manifest."""
        if self.manifest is None:
            import jax

            if not jax.config.jax_enable_x64:
                raise RuntimeError("the fault flights export float64 artifacts: enable x64 first (the CLI does)")
            from circumnav_jax.agent.export import export_agent
            from circumnav_jax.sim.closed_loop import default_closed_loop_params
            from circumnav_jax.sim.scenario import default_params

            self.art_dir = str(self.out / "artifacts")
            self.manifest = export_agent(self.art_dir, self.n, default_params(), default_closed_loop_params(self.n))
        return self.manifest

    def start(self) -> float:
        """Export, start everything, wait for READY, send START; returns t0 (time.time())."""
        from circumnav_jax.sitl.orchestration import free_udp_ports
        from circumnav_jax.sitl.world_models import initial_poses
        from circumnav_jax.studies.circumnavigation import WAYPOINTS

        n, out = self.n, self.out
        self.export()
        ports = free_udp_ports(3 * n)
        self.mav, self.feed, self.lnk = ports[:n], ports[n:2 * n], ports[2 * n:]
        for j in self.relay_from:
            self.relays[j] = Relay(("127.0.0.1", self.lnk[0]))
        for i in self.tap:
            self.taps[i] = Relay(None)
        p0, yaw0 = initial_poses(n, WAYPOINTS[0])
        env = _env()
        self.cfg_paths, self.logs, self.stats_paths, self.stderr_paths = [], [], [], []
        for i in range(n):
            peers = []
            for j in range(n):
                if j == i:
                    continue
                if j == 0 and i in self.relays:
                    peers.append("%s:%d" % self.relays[i].address)
                else:
                    peers.append(f"127.0.0.1:{self.lnk[j]}")
            if i in self.taps:
                peers.append("%s:%d" % self.taps[i].address)
            cfg = {"agent_id": i, "artifacts": self.art_dir, "initial_positions": p0.tolist(),
                   "mavlink": f"udpin:127.0.0.1:{self.mav[i]}", "feed_bind": f"127.0.0.1:{self.feed[i]}",
                   "link": {"own_id": i, "bind": f"127.0.0.1:{self.lnk[i]}", "peers": peers,
                            "hmac_key": self.key, "max_age_s": 0.3},
                   "duration_s": None, "log": str(out / f"agent{i}.cnlog"), "stats": str(out / f"agent{i}.stats.json"),
                   "vehicle_sysid": i + 1, "preflight_s": self.preflight_s, "launch_yaw": float(yaw0[i])}
            extra = dict(self.agent_cfg.get(i, {}))
            if "link" in extra:
                cfg["link"].update(extra.pop("link"))
            cfg.update(extra)
            for f in (cfg["log"], cfg["stats"]):
                if f and os.path.isfile(f):
                    os.remove(f)
            path = out / f"agent{i}.json"
            path.write_text(json.dumps(cfg, indent=1))
            self.cfg_paths.append(path)
            self.logs.append(cfg["log"])
            self.stats_paths.append(cfg["stats"])
            self.stderr_paths.append(out / f"agent{i}.stderr")
        for i, path in enumerate(self.cfg_paths):
            self.procs.append(subprocess.Popen(
                [sys.executable, "-m", "circumnav_onboard.runtime", str(path)], env=env, stdin=subprocess.PIPE,
                stdout=subprocess.PIPE, stderr=open(self.stderr_paths[i], "w"), text=True))
            if i in self.on_spawn:
                self.on_spawn[i](self.procs[-1].pid)
        wcfg = {"n_agents": n, "t0": None, "duration_s": self.duration_s, "fail_slot": None, "fail_at_s": None,
                "seed": self.seed, "mav_ports": self.mav, "feed_ports": self.feed, "out_dir": str(out),
                "autopilot": "test", "failure": "crash", "sysids": [i + 1 for i in range(n)],
                "linger_s": self.linger_s, "plot": False}
        wpath = out / "world_config.json"
        wpath.write_text(json.dumps(wcfg, indent=1))
        self.world = subprocess.Popen([sys.executable, "-m", "circumnav_jax.sitl.world", str(wpath)], env=env,
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                      stderr=open(out / "world.stderr", "w"), text=True)
        for r in (list(self.relays.values()) if self.relay_threaded else []) + list(self.taps.values()):
            r.start()
        deadline = time.time() + 300.0
        for i, p in enumerate(self.procs + [self.world]):
            line = _readline(p, max(1.0, deadline - time.time()))
            if not line or line.strip() != "READY":
                who = f"runtime {i}" if i < n else "the world"
                raise RuntimeError(f"{who} did not become ready (got {line!r}); see {out}")
        self.t0 = time.time() + 2.0 + self.preflight_s
        for p in self.procs + [self.world]:
            p.stdin.write(f"START {self.t0!r}\n")
            p.stdin.flush()
        return self.t0

    def sleep_until(self, t_rel: float) -> None:
        """Sleep until t0 + t_rel."""
        while True:
            dt = self.t0 + t_rel - time.time()
            if dt <= 0:
                return
            time.sleep(min(dt, 0.05))

    # -- the end -------------------------------------------------------------------------------
    def finish(self) -> dict:
        """At t0 + duration: SIGTERM to the runtimes (a clean stop: Hold), wait for them and
        the world; return {stats, world, returncodes, stdout, stderr}."""
        self.sleep_until(self.duration_s)
        t_stop = time.time()
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        stdout, codes = {}, {}
        for i, p in enumerate(self.procs):
            try:
                out, _ = p.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                out, _ = p.communicate()
            stdout[i], codes[i] = out or "", p.returncode
        try:
            wout, _ = self.world.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            self.world.kill()
            wout = ""
        (self.out / "world.stdout").write_text(wout or "")
        stats = {}
        for i, path in enumerate(self.stats_paths):
            if path and os.path.exists(path):
                stats[i] = json.loads(Path(path).read_text())
        world = json.loads((self.out / "world.json").read_text()) if (self.out / "world.json").exists() else {}
        stderr = {i: Path(p).read_text() for i, p in enumerate(self.stderr_paths) if Path(p).exists()}
        return {"stats": stats, "world": world, "returncodes": codes, "stdout": stdout, "stderr": stderr,
                "t0": self.t0, "t_stop": t_stop}

    def close(self) -> None:
        for p in self.procs + ([self.world] if self.world else []):
            if p.poll() is None:
                p.kill()
                p.wait()
        for r in list(self.relays.values()) + list(self.taps.values()):
            r.close()


def tick_table(log_path: str, t0: float, dt: float = 0.1) -> dict:
    """Per control tick of a runtime's flight log: k, t_k - t0, the completion time after the
    deadline t_k (ms; the update record's write time, after the setpoint went out) and the
    ``received`` flags of the update's inputs (one per neighbour slot)."""
    from circumnav_onboard.flightlog import iter_records

    ks, done, rx = [], [], []
    for r in iter_records(log_path):
        if r.kind != "update":
            continue
        k = int(r.meta["k"])
        ks.append(k)
        done.append((r.t_write - (t0 + k * dt)) * 1e3)
        rx.append(np.asarray(r.arrays["in.bool"], bool).tolist())
    ks = np.asarray(ks, int)
    return {"k": ks, "t": ks * dt, "done_ms": np.asarray(done, float), "received": rx}
