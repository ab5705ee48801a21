"""Real PX4 in the loop: find a PX4 SITL build with its SIH simulator, unpack it, and start
one PX4 instance per agent (:class:`Px4Instances`), each in its own working directory.

Where PX4 comes from (:func:`find_px4`), in order: ``--px4 PATH`` (``circumnav sitl``), the
environment variable ``CIRCUMNAV_PX4``, then ``../shared/px4-sitl`` beside this checkout
(the one the package runs from, or the working directory's).
PATH may be the directory holding ``px4-sih.tar.xz`` (as ``../shared/px4-sitl``), that
archive, an unpacked tree with ``bin/px4`` and ``etc/``, or one's own PX4-Autopilot build
directory (``build/px4_sitl_sih`` or ``build/px4_sitl_default``: ``bin/px4`` and ``etc/``).
An archive is unpacked once into the user's cache (``$XDG_CACHE_HOME/circumnav``).

PX4's ports (its start-up script ``etc/init.d-posix/px4-rc.mavlink``), instance i = 0..9:
system id i + 1; the offboard/API link sends from UDP 14580 + i to 127.0.0.1:14540 + i (the
runtime listens there: ``udpin:127.0.0.1:14540+i``); the SIH display link sends
HIL_STATE_QUATERNION (SIH's ground truth) and HEARTBEAT to 127.0.0.1:19410 + i (the world
listens there); instances above 9 share port 14549, so at most 10 run on one machine.
Concurrent runs (two test workers) take different instance numbers: each instance number is
claimed with an exclusive lock file (``fcntl.flock``) and its ports are checked free.
"""

from __future__ import annotations

import fcntl
import os
import shutil
import signal
import socket
import subprocess
import tarfile
import tempfile
import time

__all__ = ["Px4NotFound", "find_px4", "Px4Instances", "ARCHIVE", "ENV_VAR", "MAX_INSTANCES"]

ARCHIVE = "px4-sih.tar.xz"
ENV_VAR = "CIRCUMNAV_PX4"
MAX_INSTANCES = 10
HOW_TO_GET = ("no PX4 SITL found: pass --px4 PATH or set CIRCUMNAV_PX4 to a PX4 SITL build (a directory with "
              "bin/px4 and etc/, e.g. PX4-Autopilot's build/px4_sitl_sih after `make px4_sitl_sih`, or a "
              f"directory holding {ARCHIVE}); in a checkout of this project it is found in ../shared/px4-sitl")


class Px4NotFound(FileNotFoundError):
    """No usable PX4 SITL build; the message says how to get one."""


def _checkout_defaults() -> list[str]:
    """../shared/px4-sitl beside the checkout this package runs from (an editable install), and
    beside the working directory (a checkout with the package installed into a venv)."""
    here = os.path.dirname(os.path.abspath(__file__))  # circumnav_jax/sitl
    repo = os.path.dirname(os.path.dirname(here))
    out = [os.path.join(os.path.dirname(repo), "shared", "px4-sitl"),
           os.path.join(os.path.dirname(os.path.abspath(os.getcwd())), "shared", "px4-sitl")]
    return list(dict.fromkeys(out))


def _tree(path: str) -> str | None:
    """The root of an unpacked PX4 tree at or inside path (bin/px4 and etc/), else None."""
    for root in (path, os.path.join(path, "px4-sih")):
        if os.access(os.path.join(root, "bin", "px4"), os.X_OK) and os.path.isdir(os.path.join(root, "etc")):
            return root
    return None


def _cache_dir() -> str:
    """$XDG_CACHE_HOME/circumnav (~/.cache/circumnav), or one in the temporary directory when
    that is not writable."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    d = os.path.join(base, "circumnav")
    try:
        os.makedirs(d, exist_ok=True)
        if os.access(d, os.W_OK):
            return d
    except OSError:
        pass
    return os.path.join(tempfile.gettempdir(), f"circumnav-cache-{os.getuid()}")


def _unpack(archive: str) -> str:
    st = os.stat(archive)
    dest = os.path.join(_cache_dir(), f"px4-sih-{st.st_size}-{int(st.st_mtime)}")
    root = _tree(dest)
    if root:
        return root
    os.makedirs(_cache_dir(), exist_ok=True)
    tmp = tempfile.mkdtemp(dir=_cache_dir(), prefix=".unpack-")
    try:
        with tarfile.open(archive) as tf:
            if hasattr(tarfile, "data_filter"):  # Python >= 3.12 (and patched 3.8+): no links out, no devices
                tf.extractall(tmp, filter="data")
            else:
                tf.extractall(tmp)  # noqa: S202 - our own archive
        try:
            os.rename(tmp, dest)
        except OSError:  # another process unpacked it first
            shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    root = _tree(dest)
    if root is None:
        raise Px4NotFound(f"{archive} holds no bin/px4 and etc/ (unpacked into {dest})")
    return root


def find_px4(path: str | None = None) -> str:
    """The root of a PX4 SITL tree (``bin/px4``, ``etc/``), unpacking an archive if needed
    (module docstring); :class:`Px4NotFound` saying how to get one otherwise."""
    given = path or os.environ.get(ENV_VAR)
    candidates = [given] if given else _checkout_defaults()
    for c in candidates:
        c = os.path.abspath(os.path.expanduser(c))
        if os.path.isfile(c) and c.endswith((".tar.xz", ".tar.gz", ".tar")):
            return _unpack(c)
        if os.path.isfile(c) and os.path.basename(c) == "px4":  # .../bin/px4
            root = _tree(os.path.dirname(os.path.dirname(c)))
            if root:
                return root
        if os.path.isdir(c):
            root = _tree(c)
            if root:
                return root
            if os.path.isfile(os.path.join(c, ARCHIVE)):
                return _unpack(os.path.join(c, ARCHIVE))
        if given:
            raise Px4NotFound(f"{c} is not a PX4 SITL build ({'--px4' if path else ENV_VAR}); " + HOW_TO_GET)
    raise Px4NotFound(HOW_TO_GET)


def instance_ports(i: int) -> dict:
    """The UDP ports of PX4 instance i (module docstring)."""
    return {"offboard_remote": 14540 + i, "offboard_local": 14580 + i, "gcs_local": 18570 + i,
            "sih_remote": 19410 + i, "sih_local": 19450 + i}


def _ports_free(i: int) -> bool:
    for port in instance_ports(i).values():
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        finally:
            s.close()
    return True


class Px4Instances:
    """N PX4 SITL SIH instances (a context manager): :meth:`start` claims N free instance
    numbers, starts ``bin/px4 -d -i I etc`` in ``work_dir/px4_I`` (fresh: no parameters from an
    earlier run), and :meth:`stop` sends SIGTERM (SIGKILL after 5 s). ``instances[a]`` is agent
    a's PX4 instance number: its system id is instances[a] + 1 and its ports are
    :func:`instance_ports`."""

    def __init__(self, root: str, n: int, work_dir: str):
        if not 1 <= n <= MAX_INSTANCES:
            raise ValueError(f"PX4 SITL runs 1..{MAX_INSTANCES} instances on one machine, asked for {n}")
        self.root, self.n, self.work_dir = root, int(n), work_dir
        self.instances: list[int] = []
        self.procs: list[subprocess.Popen] = []
        self._locks: list = []
        self.started_at: float | None = None

    def _claim(self) -> None:
        lock_dir = os.path.join(tempfile.gettempdir(), "circumnav-px4-locks")
        os.makedirs(lock_dir, exist_ok=True)
        for i in range(MAX_INSTANCES):
            if len(self.instances) == self.n:
                return
            fh = open(os.path.join(lock_dir, f"instance{i}.lock"), "w")  # noqa: SIM115 - held while running
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                fh.close()
                continue
            if not _ports_free(i):
                fh.close()
                continue
            self._locks.append(fh)
            self.instances.append(i)
        if len(self.instances) < self.n:
            got = len(self.instances)
            self.release()
            self.instances = []
            raise RuntimeError(f"only {got} of the {self.n} PX4 instances asked for are free on this "
                               f"machine (instance numbers 0..{MAX_INSTANCES - 1}; their UDP ports in use)")

    def start(self) -> Px4Instances:
        self._claim()
        env = dict(os.environ, PX4_SIM_MODEL="sihsim_quadx", PX4_SIMULATOR="sihsim")
        try:
            for i in self.instances:
                wd = os.path.join(self.work_dir, f"px4_{i}")
                shutil.rmtree(wd, ignore_errors=True)
                os.makedirs(wd)
                log = open(os.path.join(wd, "px4.log"), "w")  # noqa: SIM115 - the child owns it
                self.procs.append(subprocess.Popen(
                    [os.path.join(self.root, "bin", "px4"), "-d", "-i", str(i), os.path.join(self.root, "etc")],
                    cwd=wd, env=env, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                    start_new_session=True))
                log.close()
        except BaseException:
            self.stop()
            raise
        self.started_at = time.time()
        return self

    def check_alive(self) -> None:
        for i, p in zip(self.instances, self.procs):
            if p.poll() is not None:
                raise RuntimeError(f"PX4 instance {i} exited with code {p.returncode}; see "
                                   f"{os.path.join(self.work_dir, f'px4_{i}', 'px4.log')}")

    def stop(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                except OSError:
                    pass
        t_end = time.time() + 5.0
        for p in self.procs:
            try:
                p.wait(timeout=max(0.1, t_end - time.time()))
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except OSError:
                    pass
                p.wait(timeout=5)
        self.procs = []
        self.release()

    def release(self) -> None:
        for fh in self._locks:
            try:
                fh.close()  # closing drops the flock
            except OSError:
                pass
        self._locks = []

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()
