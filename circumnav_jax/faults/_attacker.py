"""The neighbour-link attacker of the packet fault section (:mod:`.packets`): it hears the
genuine packets a sender puts on the air (their plaintext header and payload; it has no key)
and makes bad packets of eight kinds from them, drawn from an explicit NumPy Generator.

Kinds (what a correct receiver must answer, :data:`EXPECTED`):

- ``forged``: the right format claiming a real sender, a fresh timestamp and a newer seq,
  with a tag from a wrong key, without a tag, or with a genuine packet's old tag after its
  header was rewritten (``hmac``/``auth_mode``);
- ``replayed``: a genuine packet already delivered, re-sent 0.05 to 3 s later (``late``,
  ``out_of_order`` or ``duplicate``);
- ``duplicated``: the newest genuine packet again, at once (``duplicate``);
- ``reordered``: the genuine packet before the newest, after it (``out_of_order``);
- ``truncated``: a genuine packet cut at a random length (``short``/``length``);
- ``oversized``: a genuine packet with 1 to 2048 bytes appended, or padded to 8 to 64 KB
  (``length``);
- ``tampered``: a genuine packet with one random bit flipped (``hmac``, or an earlier check);
- ``garbage``: random bytes of random length, half of them starting with the magic and
  version (``short``, ``magic``, ``version``, ``auth_mode``, ``schema``, ``length``).
"""

from __future__ import annotations

import hashlib
import math

import numpy as np

from circumnav_onboard import link as L

__all__ = ["KINDS", "EXPECTED", "Attacker", "digest"]

KINDS = ("forged", "replayed", "duplicated", "reordered", "truncated", "oversized", "tampered", "garbage")

EXPECTED = {
    "forged": {"hmac", "auth_mode"},
    "replayed": {"late", "out_of_order", "duplicate"},
    "duplicated": {"duplicate", "late", "out_of_order"},  # a newer genuine one may have come in between
    "reordered": {"out_of_order", "late", "duplicate"},
    "truncated": {"short", "length"},
    "oversized": {"length"},
    "tampered": {"hmac", "magic", "version", "auth_mode", "schema", "non_finite", "late", "future", "own"},
    "garbage": {"short", "magic", "version", "auth_mode", "schema", "length"},
}
"""The drop reasons a correct link gives each kind (a tampered bit may land in the header)."""


def digest(data: bytes) -> str:
    """What the link's ``accepted_record`` keeps of a packet (first 16 hex digits of SHA-256)."""
    return hashlib.sha256(bytes(data)).hexdigest()[:16]


class Attacker:
    """Makes bad packets (:meth:`make`) from the genuine ones it heard (:meth:`observe`)."""

    def __init__(self, schema: L.Schema, rng: np.random.Generator, *, history_s: float = 4.0):
        self.schema = schema
        self.rng = rng
        self.history_s = float(history_s)
        self.heard: list[tuple[float, bytes, int, int, float]] = []  # (t, data, sender, seq, timestamp)
        self._wrong_key = bytes(rng.integers(0, 256, 32, dtype=np.uint8))

    def observe(self, t: float, data: bytes) -> None:
        """A genuine packet on the air at t (only its plaintext is read)."""
        if len(data) < L.HEADER.size:
            return
        _, _, _, sender, seq, ts, _ = L.HEADER.unpack_from(data, 0)
        self.heard.append((float(t), bytes(data), int(sender), int(seq), float(ts)))
        while self.heard and self.heard[0][0] < t - self.history_s:
            self.heard.pop(0)

    def _payload(self, data: bytes) -> dict:
        flat = np.frombuffer(data, dtype="<f8", count=self.schema.size, offset=L.HEADER.size)
        out, off = {}, 0
        for (name, shape), n in zip(self.schema.fields, self.schema.sizes):
            out[name] = flat[off:off + n].reshape(shape).copy()
            off += n
        return out

    def make(self, kind: str, now: float) -> bytes:
        """One bad packet of ``kind`` at time ``now`` (a kind that needs a genuine packet and
        has none yet falls back to ``garbage``)."""
        rng, h = self.rng, self.heard
        if not h and kind != "garbage":
            kind = "garbage"
        if kind == "forged":
            _, data, sender, seq, _ = h[-1]
            fields = self._payload(data)
            fields = {k: np.where(np.isfinite(v), v + rng.normal(0.0, 1.0, v.shape), 0.0) for k, v in fields.items()}
            if rng.random() < 0.2:
                sender = int(rng.choice([0, 2, 3, 7, 0xFFFF]))
            seq, variant = seq + int(rng.integers(1, 50)), int(rng.integers(0, 3))
            if variant == 0:
                return L.encode(self.schema, sender, seq, now, fields, key=self._wrong_key)
            if variant == 1:
                return L.encode(self.schema, sender, seq, now, fields, key=None)
            body = bytearray(data)  # a genuine packet made to look fresh, its tag kept
            L.HEADER.pack_into(body, 0, L.MAGIC, L.VERSION, L.FLAG_HMAC, sender, seq, now, self.schema.hash)
            return bytes(body)
        if kind == "replayed":
            age = math.exp(rng.uniform(math.log(0.05), math.log(3.0)))
            ts = np.array([t for t, *_ in h])
            return h[int(np.argmin(np.abs(ts - (now - age))))][1]
        if kind == "duplicated":
            return h[-1][1]
        if kind == "reordered":
            return h[-2][1] if len(h) > 1 else h[-1][1]
        if kind == "truncated":
            data = h[int(rng.integers(0, len(h)))][1]
            return data[:int(rng.integers(0, len(data)))]
        if kind == "oversized":
            data = h[-1][1]
            n = int(rng.integers(1, 2049)) if rng.random() < 0.9 else int(rng.integers(8000, 65000)) - len(data)
            return data + bytes(rng.integers(0, 256, n, dtype=np.uint8))
        if kind == "tampered":
            data = bytearray(h[int(rng.integers(max(0, len(h) - 5), len(h)))][1])
            bit = int(rng.integers(0, 8 * len(data)))
            data[bit // 8] ^= 1 << (bit % 8)
            return bytes(data)
        if kind == "garbage":
            n = int(rng.integers(0, 1500))
            body = bytes(rng.integers(0, 256, n, dtype=np.uint8))
            if rng.random() < 0.5:
                body = L.MAGIC + bytes([L.VERSION]) + body
            return body
        raise ValueError(f"unknown kind {kind!r}; kinds: {KINDS}")
