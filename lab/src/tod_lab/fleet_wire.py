"""The load test's recordings and its fast, correctly authenticated encoder (``tod bench fleet``).

Recordings: a few vehicles simulated in-process by the lab's own closed loop
(:func:`tod_lab.simulate.simulate_fleet`: vehicle-sim's step loop, operator-sim's
driver, the MITM relay and its attack model), some of them attacked. A recording
keeps, per tick, the telemetry as delivered and the operator's command as sent (what
the detector receives live), serialized once **without** header and authenticator.

Replay: vehicle ``i`` replays recording ``i % R`` from a tick offset under its own id
(keeping the recording's ``seq``, which the telemetry's command echo refers to), its own epoch
and the wall clock of the moment it is published. A message is
``header | body | auth``: the header (field 1) is encoded by hand, the body bytes are
the recording's, and since protobuf serializes fields in number order, ``header | body``
*is* the deterministic serialization with the authenticator cleared that the SecOC
tag covers (:mod:`tod_common.secoc`); the tag is HMAC-SHA256/128 under the vehicle's
derived key from a keyed state that already absorbed the per-stream prefix. The
result is byte for byte what ``Signer.payload`` makes (checked by :func:`self_check`
with the real :class:`~tod_common.secoc.Verifier`), at a fraction of the cost, so that
the generator measures the detector rather than itself.
"""

from __future__ import annotations

import dataclasses
import hashlib
import hmac
import pickle
import struct
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

from tod_common.keyring import ALG_HMAC, Keyring
from tod_common.secoc import TAG_BYTES, Signer, Verifier, auth_input, binding
from tod_mitm_proxy.attacks import AttackSpec, Trigger
from tod_operator_sim.mission import Mission, generate_mission
from tod_proto import SCHEMA_VERSION, codec, keys, tod_pb2

#: Where the recorded attacks start (sim seconds into the recording) and how long they last.
ATTACK_AT_S = 30.0
ATTACK_DURATION_S = 2.0
#: The placeholder vehicle id of the recordings (every replay uses its own).
REC_VID = "rec-0"


@dataclass(frozen=True)
class Recording:
    """One simulated vehicle: per tick the telemetry and the command bodies (no header, no auth)."""

    mission: Mission
    t_sim: tuple[float, ...]
    telemetry: tuple[bytes, ...]
    commands: tuple[bytes, ...]
    #: the recorded header seq of each tick's telemetry and command (replays keep them: the telemetry's
    #: command echo names the executed command by its seq)
    telemetry_seq: tuple[int, ...]
    command_seq: tuple[int, ...]
    #: the first tick whose delivered command the attack modified (None: a clean recording)
    attack_tick: int | None
    attack: str | None

    def __len__(self) -> int:
        return len(self.t_sim)


def _body(msg: Any) -> bytes:
    m = type(msg)()
    m.CopyFrom(msg)
    m.ClearField("header")
    m.ClearField("auth")
    return bytes(m.SerializeToString(deterministic=True))


def record(n_clean: int = 6, attacks: Sequence[tuple[str, float, bool]] = (("pulse", 90.0, False),
                                                                            ("pulse", 45.0, True)),
           *, seconds: float = 120.0, seed: int = 7) -> list[Recording]:
    """``n_clean`` clean recordings and one per attack ``(profile, magnitude_deg, stealth)``, each
    ``seconds`` of sim time (or its mission), simulated in one vectorized step loop."""
    from tod_lab.simulate import SimSpec, simulate_fleet

    specs = []
    n = n_clean + len(attacks)
    for j in range(n):
        m = generate_mission(seed + j, REC_VID)
        atk: tuple[AttackSpec, ...] = ()
        if j >= n_clean:
            profile, mag, stealth = attacks[j - n_clean]
            atk = (AttackSpec(vehicle_id=REC_VID, profile=cast(Any, profile), magnitude_deg=mag,
                              duration_s=ATTACK_DURATION_S, trigger=Trigger(kind="at_time", t_sim=ATTACK_AT_S),
                              stealth=stealth),)
        specs.append(SimSpec(m, ("ev1", "ev2", "ev4")[j % 3], REC_VID, driver_seed=seed + j, noise_seed=seed + j,
                             plant="spread", plant_seed=seed + j, attacks=atk, max_t_s=seconds, tail_s=seconds))
    out = []
    for j, tr in enumerate(simulate_fleet(specs, batch_seed=seed)):
        k_atk = next((k for k, a in enumerate(tr.attacked) if a), None)
        label = None
        if j >= n_clean:
            profile, mag, stealth = attacks[j - n_clean]
            label = f"{profile} {mag:g} deg{' stealth' if stealth else ''}"
        out.append(Recording(tr.spec.mission, tuple(float(m.header.t_sim) for m in tr.telemetry),
                             tuple(_body(m) for m in tr.telemetry), tuple(_body(m) for m in tr.sent),
                             tuple(int(m.header.seq) for m in tr.telemetry), tuple(int(m.header.seq) for m in tr.sent),
                             k_atk, label))
    return out


def save(recs: Sequence[Recording], path: Path) -> None:
    path.write_bytes(pickle.dumps(list(recs), protocol=pickle.HIGHEST_PROTOCOL))


def load(path: Path) -> list[Recording]:
    """The recordings this run wrote (a file of our own, in the run's temporary directory)."""
    recs: list[Recording] = pickle.loads(path.read_bytes())
    return recs


def mission_for(rec: Recording, vid: str) -> Mission:
    return dataclasses.replace(rec.mission, vehicle_id=vid, mission_id=f"{rec.mission.mission_id}-{vid}")


# -- protobuf wire encoding by hand (only what the header and the authenticator need) --------------

def _varint(v: int) -> bytes:
    if v < 0:
        v += 1 << 64
    out = bytearray()
    while v >= 0x80:
        out.append((v & 0x7F) | 0x80)
        v >>= 7
    out.append(v)
    return bytes(out)


def _ld(field: int, data: bytes) -> bytes:
    return _varint(field << 3 | 2) + _varint(len(data)) + data


_SCHEMA = _varint(1 << 3 | 0) + _varint(SCHEMA_VERSION)


def header_field(vid_field: bytes, seq: int, t_sim: float, t_wall_ns: int) -> bytes:
    """Field 1 (Header) as protobuf bytes; ``vid_field`` is the pre-encoded field 2. Zero values are omitted,
    as proto3 serialization does."""
    parts = [_SCHEMA, vid_field]
    if seq:
        parts.append(b"\x18" + _varint(seq))
    if t_sim != 0.0:
        parts.append(b"\x21" + struct.pack("<d", t_sim))
    if t_wall_ns:
        parts.append(b"\x28" + _varint(t_wall_ns))
    h = b"".join(parts)
    return b"\x0a" + _varint(len(h)) + h


class StreamEncoder:
    """Encodes (and with a keyring signs) the messages of one (vehicle, stream) as a publisher would."""

    def __init__(self, vid: str, stream: str, type_name: str, keyring: Keyring | None, role: str,
                 epoch: int) -> None:
        self.vid_field = _ld(2, vid.encode())
        self.state: Any = None
        self.auth_prefix = b""
        if keyring is not None:
            key = keyring.signing_key(role, ALG_HMAC)
            if key is None:
                raise ValueError(f"no current {ALG_HMAC} key of role {role} in the key file")
            prefix = auth_input(type_name, binding(vid, stream), key.id, key.alg, epoch, b"")
            self.state = hmac.new(keyring.hmac_key(key, vid), prefix, hashlib.sha256)
            # Authenticator{key_id=1, alg=2, epoch=3, tag=4}: everything but the tag is fixed per stream
            self.auth_prefix = (_ld(1, key.id.encode()) + _ld(2, key.alg.encode())
                                + (b"\x18" + _varint(epoch) if epoch else b""))
        self.tag_len = TAG_BYTES[ALG_HMAC]

    def encode(self, body: bytes, seq: int, t_sim: float, t_wall_ns: int) -> bytes:
        data = header_field(self.vid_field, seq, t_sim, t_wall_ns) + body
        if self.state is None:
            return data
        h = self.state.copy()
        h.update(data)
        tag = h.digest()[: self.tag_len]
        return data + _ld(30, self.auth_prefix + _ld(4, tag))


def self_check(recs: Sequence[Recording], keyring: Keyring | None) -> None:
    """Encode one message of each stream per recording and check it against the real codec (and, with keys,
    that it equals ``Signer.payload`` and passes the real :class:`Verifier`). Raises AssertionError."""
    signers = {role: Signer(keyring, role, epoch=12345) for role in ("vehicle", "operator")} if keyring else {}
    verifier = Verifier(keyring, require=True) if keyring else None
    for r, rec in enumerate(recs):
        vid = f"check-{r}"
        for stream, cls, role, bodies in ((keys.TELEMETRY, tod_pb2.Telemetry, "vehicle", rec.telemetry),
                                          (keys.CMD_OPERATOR, tod_pb2.ControlCommand, "operator", rec.commands)):
            enc = StreamEncoder(vid, stream, cls.DESCRIPTOR.full_name, keyring, role, 12345)
            payload = enc.encode(bodies[0], 7, rec.t_sim[0] + 0.1, time.time_ns())
            msg: Any = codec.decode(cls, payload, key_vehicle=vid)
            assert msg.header.vehicle_id == vid and msg.header.seq == 7, msg.header
            if keyring is not None and verifier is not None:
                ref = cls()
                ref.ParseFromString(payload)
                ref.ClearField("auth")
                assert signers[role].payload(ref, stream) == payload, f"{stream}: encoding differs from Signer"
                verifier.verify(cls.FromString(payload), stream)
