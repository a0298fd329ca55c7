"""SecOC-style authentication (tod_common.secoc) and its key file (tod_common.keyring): pure, no I/O but tmp files."""

from __future__ import annotations

import base64
import json
import os
import stat
from pathlib import Path
from typing import Any

import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st

from tod_common import keyring as kr
from tod_common import secoc, secoc_bench
from tod_proto import codec, tod_pb2

DOC = kr.generate()
RING = kr.parse_keyring(DOC)


def _cmd(seq: int = 1, t: float = 1.0, vid: str = "van-1", sw: float = 12.5) -> tod_pb2.ControlCommand:
    return tod_pb2.ControlCommand(header=codec.header(vid, seq, t), steering_wheel_deg=sw, accelerator_pct=20.0)


def _tel(seq: int = 1, t: float = 1.0, vid: str = "van-1") -> tod_pb2.Telemetry:
    m = tod_pb2.Telemetry(header=codec.header(vid, seq, t), config=tod_pb2.DRIVETRAIN_CONFIG_EV4, velocity_mps=8.0,
                          yaw_rate_radps=0.1, wheel_speed_radps=[1.0, 2.0, 3.0, 4.0], faults=["x"],
                          echo=tod_pb2.CommandEcho(seq=3, steering_wheel_deg=4.0), health=tod_pb2.HEALTH_STATUS_OK)
    m.motors.add(position=tod_pb2.MOTOR_POSITION_REAR, speed_rpm=100.0)
    return m


def _ev(seq: int = 0, vid: str = "van-1") -> tod_pb2.ContextEvent:
    return tod_pb2.ContextEvent(header=codec.header(vid, seq, 2.0), event_id="e1", kind=tod_pb2.CONTEXT_KIND_WEATHER,
                                radius_m=100.0, active=True)


def _mission(seq: int = 0) -> tod_pb2.Mission:
    return tod_pb2.Mission(header=codec.header("van-1", seq, 0.0), mission_id="m1", geojson='{"type": "x"}')


def _verifier(**kw: Any) -> secoc.Verifier:
    return secoc.Verifier(RING, require=kw.pop("require", True), **kw)


def _reason(v: secoc.Verifier, msg: Any, stream: str) -> str:
    with pytest.raises(secoc.AuthError) as err:
        v.verify(msg, stream)
    return err.value.reason


def _decoded(payload: bytes, cls: Any) -> Any:
    return codec.decode(cls, payload, key_vehicle=None)


@pytest.mark.parametrize(("make", "role", "stream", "recv"), [
    (_cmd, "operator", "cmd/operator", "cmd/vehicle"),
    (_tel, "vehicle", "telemetry/raw", "telemetry"),
    (_ev, "operator", "context", "context"),
    (_ev, "infrastructure", "context", "context"),
    (_mission, "operator", "mission", "mission"),
])
def test_signed_messages_verify_across_the_relay_hop(make: Any, role: str, stream: str, recv: str) -> None:
    signer = secoc.Signer(RING, role)
    payload = signer.payload(make(), stream)
    msg = _decoded(payload, type(make()))
    alg = secoc.POLICY[msg.DESCRIPTOR.full_name][0]
    assert msg.auth.alg == alg and len(msg.auth.tag) == secoc.TAG_BYTES[alg] and msg.auth.epoch == signer.epoch
    key_id = msg.auth.key_id
    plain = type(msg)()
    plain.CopyFrom(msg)
    plain.ClearField("auth")
    verdict = _verifier().verify(msg, recv)
    assert verdict.role == role and verdict.authenticated and verdict.key_id == key_id
    assert msg == plain  # the authenticator is consumed, nothing else changes


_SIGNED_CMD = secoc.Signer(RING, "operator").payload(_cmd(), "cmd/operator")


@settings(max_examples=300, deadline=None)
@given(bit=st.integers(0, len(_SIGNED_CMD) * 8 - 1))
def test_any_bit_flip_is_rejected(bit: int) -> None:
    payload = _SIGNED_CMD
    flipped = bytearray(payload)
    flipped[bit // 8] ^= 1 << (bit % 8)
    try:
        msg = codec.decode(tod_pb2.ControlCommand, bytes(flipped))
    except codec.BadMessage:
        return  # rejected before authentication (malformed, out of range, ...): also never accepted
    with pytest.raises(secoc.AuthError) as err:
        _verifier(max_age_s=None).verify(msg, "cmd/vehicle")
    assert err.value.reason in ("bad_tag", "unknown_key", "missing")


def test_a_value_bit_flip_is_a_bad_tag() -> None:
    payload = bytearray(secoc.Signer(RING, "operator").payload(_cmd(), "cmd/operator"))
    i = payload.index(b"\x11") + 1  # field 2 (steering, double): flip its lowest mantissa bit
    payload[i] ^= 1
    msg = codec.decode(tod_pb2.ControlCommand, bytes(payload))
    assert msg.steering_wheel_deg != 12.5
    assert _reason(_verifier(), msg, "cmd/vehicle") == "bad_tag"


def test_a_payload_of_another_type_another_vehicle_or_stream_fails() -> None:
    v = _verifier()
    # signed telemetry read as a command: the vehicle's HMAC key may not sign commands
    tel_bytes = secoc.Signer(RING, "vehicle").payload(_tel(), "telemetry/raw")
    as_cmd = codec.decode(tod_pb2.ControlCommand, tel_bytes)
    assert as_cmd.HasField("auth")
    assert _reason(v, as_cmd, "cmd/vehicle") == "unknown_key"
    cmd_bytes = secoc.Signer(RING, "operator").payload(_cmd(), "cmd/operator")
    # another vehicle: the header names van-2 (so the codec's key check passes on tod/van-2/...)
    m = _decoded(cmd_bytes, tod_pb2.ControlCommand)
    m.header.vehicle_id = "van-2"
    assert _reason(v, m, "cmd/vehicle") == "bad_tag"
    # the same ContextEvent signed for the context stream does not verify as ... a mission stream binding
    ev_bytes = secoc.Signer(RING, "operator").payload(_ev(), "context")
    assert _reason(v, _decoded(ev_bytes, tod_pb2.ContextEvent), "mission") == "bad_tag"
    with pytest.raises(ValueError, match="carries no authenticator"):
        v.verify(_decoded(ev_bytes, tod_pb2.ContextEvent), "alerts")


def test_replays_and_stale_messages_are_rejected() -> None:
    v = _verifier()
    s = secoc.Signer(RING, "operator")
    first = s.payload(_cmd(seq=5, t=10.0), "cmd/operator")
    v.verify(_decoded(first, tod_pb2.ControlCommand), "cmd/vehicle")
    assert _reason(v, _decoded(first, tod_pb2.ControlCommand), "cmd/vehicle") == "stale"  # replay
    older = s.payload(_cmd(seq=4, t=9.9), "cmd/operator")
    assert _reason(v, _decoded(older, tod_pb2.ControlCommand), "cmd/vehicle") == "stale"
    late = s.payload(_cmd(seq=6, t=10.0 - secoc.T_SIM_WINDOW_S - 0.1), "cmd/operator")
    assert _reason(v, _decoded(late, tod_pb2.ControlCommand), "cmd/vehicle") == "stale"
    ok = s.payload(_cmd(seq=7, t=10.0 - secoc.T_SIM_WINDOW_S + 0.1), "cmd/operator")
    assert v.verify(_decoded(ok, tod_pb2.ControlCommand), "cmd/vehicle").role == "operator"
    # streams are separate: another vehicle's seq 0 is fine
    other = s.payload(_cmd(seq=0, t=0.0, vid="van-2"), "cmd/operator")
    v.verify(_decoded(other, tod_pb2.ControlCommand), "cmd/vehicle")
    # a forged message never updates the state: the stream goes on at seq 8
    forged = _decoded(s.payload(_cmd(seq=1000, t=10.0), "cmd/operator"), tod_pb2.ControlCommand)
    forged.steering_wheel_deg = 100.0
    assert _reason(v, forged, "cmd/vehicle") == "bad_tag"
    v.verify(_decoded(s.payload(_cmd(seq=8, t=10.1), "cmd/operator"), tod_pb2.ControlCommand), "cmd/vehicle")


def test_missions_may_be_delivered_again_but_not_rolled_back() -> None:
    v = _verifier()
    s = secoc.Signer(RING, "operator")
    m1 = s.payload(_mission(seq=1), "mission")
    v.verify(_decoded(m1, tod_pb2.Mission), "mission")
    v.verify(_decoded(m1, tod_pb2.Mission), "mission")  # the queryable answers the same mission
    assert _reason(v, _decoded(s.payload(_mission(seq=0), "mission"), tod_pb2.Mission), "mission") == "stale"
    old = _mission(seq=3)
    old.header.t_wall_ns -= 3600 * 10**9  # issued an hour ago, asked now: accepted (a mission is a document)
    assert secoc.Verifier(RING, require=True).verify(
        _decoded(secoc.Signer(RING, "operator").payload(old, "mission"), tod_pb2.Mission), "mission").authenticated


def test_epochs_restart_forward_only() -> None:
    now = [10**18]
    v = _verifier(clock_ns=lambda: now[0])

    def cmd(s: secoc.Signer, seq: int, wall: int) -> tod_pb2.ControlCommand:
        c = _cmd(seq=seq, t=0.1 * seq)
        c.header.t_wall_ns = wall
        return _decoded(s.payload(c, "cmd/operator"), tod_pb2.ControlCommand)

    a, b, c = (secoc.Signer(RING, "operator") for _ in range(3))
    v.verify(cmd(a, 100, now[0]), "cmd/vehicle")
    recorded = cmd(a, 101, now[0] + 1)
    v.verify(cmd(b, 0, now[0] + 2), "cmd/vehicle")  # the operator restarted: seq and t_sim start again
    assert _reason(v, recorded, "cmd/vehicle") == "stale"  # the previous run replayed: retired epoch
    skew = int(secoc.EPOCH_SKEW_S * 1e9)
    assert _reason(v, cmd(c, 0, now[0] + 2 - skew - 1), "cmd/vehicle") == "stale"  # older than the current epoch
    # first contact with a stream: not older than MAX_AGE_S by the receiver's clock
    fresh = secoc.Verifier(RING, require=True, clock_ns=lambda: now[0])
    old = cmd(secoc.Signer(RING, "operator"), 0, now[0] - int(secoc.MAX_AGE_S * 1e9) - 1)
    assert _reason(fresh, old, "cmd/vehicle") == "stale"


def test_missing_unknown_and_wrong_role() -> None:
    plain = _cmd()
    assert _reason(_verifier(), plain, "cmd/vehicle") == "missing"
    assert _verifier(require=False).verify(plain, "cmd/vehicle") is secoc.UNAUTHENTICATED
    assert secoc.Verifier(None, require=False).verify(plain, "cmd/vehicle").role is None
    with pytest.raises(ValueError, match="needs a keyring"):
        secoc.Verifier(None, require=True)
    # a signed message is checked even when auth is not required
    signed = _decoded(secoc.Signer(RING, "operator").payload(_cmd(), "cmd/operator"), tod_pb2.ControlCommand)
    signed.auth.key_id = "nope"
    assert _reason(_verifier(require=False), signed, "cmd/vehicle") == "unknown_key"
    signed = _decoded(secoc.Signer(RING, "operator").payload(_cmd(), "cmd/operator"), tod_pb2.ControlCommand)
    signed.auth.tag = signed.auth.tag[:8]
    assert _reason(_verifier(), signed, "cmd/vehicle") == "bad_tag"
    # the vehicle may not sign commands, the detector/vehicles cannot sign context events with HMAC
    with pytest.raises(ValueError, match="may not sign"):
        secoc.Signer(RING, "vehicle").sign(_cmd(), "cmd/operator")
    veh_key = RING.signing_key("vehicle", kr.ALG_HMAC)
    assert veh_key is not None
    forged = _cmd()
    secoc.Signer(RING, "vehicle")._tag(forged, "cmd/operator", veh_key, 1)
    assert _reason(_verifier(), forged, "cmd/vehicle") == "unknown_key"
    ev = _ev()
    secoc.Signer(RING, "operator")._tag(ev, "context", veh_key, 1)  # an HMAC tag on a context event
    assert _reason(_verifier(), ev, "context") == "unknown_key"


def test_public_keys_verify_but_cannot_sign_and_the_insider_resigns_only_hmac() -> None:
    pub = kr.parse_keyring(kr.public_only(DOC))
    assert pub.signing_key("operator", kr.ALG_ED25519) is None
    assert pub.signing_key("operator", kr.ALG_HMAC) is not None
    ev = _decoded(secoc.Signer(RING, "infrastructure").payload(_ev(), "context"), tod_pb2.ContextEvent)
    assert secoc.Verifier(pub, require=True).verify(ev, "context").role == "infrastructure"
    assert not secoc.Signer(pub, "operator").can_sign("tod.v1.Mission")
    # insider: a rewritten command re-signed under its own key id and epoch verifies; a context event does not
    s = secoc.Signer(RING, "operator")
    cmd = _decoded(s.payload(_cmd(), "cmd/operator"), tod_pb2.ControlCommand)
    cmd.steering_wheel_deg = 200.0
    assert secoc.resign(RING, cmd, "cmd/vehicle")
    assert cmd.auth.epoch == s.epoch
    assert _verifier().verify(cmd, "cmd/vehicle").role == "operator"
    ev.radius_m = 50_000.0
    assert not secoc.resign(RING, ev, "context")
    assert not secoc.resign(RING, _cmd(), "cmd/vehicle")  # nothing to re-sign


def test_rotation_keeps_old_keys_for_verification() -> None:
    old_payload = secoc.Signer(RING, "vehicle").payload(_tel(), "telemetry/raw")
    doc2 = kr.rotate(DOC)
    ring2 = kr.parse_keyring(doc2)
    assert len(ring2.keys) == 2 * len(RING.keys)
    new_payload = secoc.Signer(ring2, "vehicle").payload(_tel(seq=2, t=1.1), "telemetry/raw")
    new_key = _decoded(new_payload, tod_pb2.Telemetry).auth.key_id
    assert new_key != _decoded(old_payload, tod_pb2.Telemetry).auth.key_id
    v = secoc.Verifier(ring2, require=True)
    v.verify(_decoded(old_payload, tod_pb2.Telemetry), "telemetry")
    v.verify(_decoded(new_payload, tod_pb2.Telemetry), "telemetry")
    assert _reason(_verifier(), _decoded(new_payload, tod_pb2.Telemetry), "telemetry") == "unknown_key"


def test_hmac_keys_are_diversified_per_vehicle() -> None:
    key = RING.signing_key("vehicle", kr.ALG_HMAC)
    assert key is not None and key.secret is not None
    k1, k2 = RING.hmac_key(key, "van-1"), RING.hmac_key(key, "van-2")
    assert k1 != k2 and len(k1) == 32 and k1 != key.secret
    assert k1 == kr.derive_hmac_key(key.secret, key.id, "van-1")


def test_freshness_state_is_bounded() -> None:
    v = _verifier(max_streams=3)
    s = secoc.Signer(RING, "vehicle")
    for i in range(10):
        v.verify(_decoded(s.payload(_tel(vid=f"van-{i}"), "telemetry/raw"), tod_pb2.Telemetry), "telemetry")
    assert len(v.freshness) == 3


# -- key file ----------------------------------------------------------------------------------------

def test_key_file_round_trip_mode_and_env(tmp_path: Path) -> None:
    path = tmp_path / "keys.json"
    kr.write_key_file(path, DOC)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert kr.mode_warning(path) is None
    with pytest.raises(FileExistsError):
        kr.write_key_file(path, DOC)
    ring = kr.read_key_file(path)
    assert ring.ids() == RING.ids()
    assert kr.load_keyring(environ={}) is None
    assert kr.load_keyring(environ={kr.ENV_FILE: str(path)}).ids() == RING.ids()  # type: ignore[union-attr]
    assert kr.load_keyring(environ={kr.ENV_INLINE: json.dumps(DOC)}).ids() == RING.ids()  # type: ignore[union-attr]
    os.chmod(path, 0o644)
    assert "chmod 600" in (kr.mode_warning(path) or "")
    text = json.dumps(kr.describe(ring))
    for entry in DOC["keys"]:  # describe never shows a secret
        for part in ("secret", "private"):
            if part in entry:
                assert entry[part] not in text


@pytest.mark.parametrize(("mutate", "match"), [
    (lambda d: d.update(schema="x"), "not a key file"),
    (lambda d: d.update(keys=[]), "non-empty"),
    (lambda d: d["keys"][0].update(id="bad id!"), "id must match"),
    (lambda d: d["keys"][0].update(role="root"), "role must be"),
    (lambda d: d["keys"][0].update(alg="md5"), "alg must be"),
    (lambda d: d["keys"][0].update(secret="***"), "not valid base64"),
    (lambda d: d["keys"][0].update(secret=base64.b64encode(b"short").decode()), "must be 32 bytes"),
    (lambda d: d["keys"][0].update(extra=1), "unknown fields"),
    (lambda d: d["keys"].append(dict(d["keys"][0])), "duplicate key id"),
    (lambda d: d["current"]["operator"].update({"hmac-sha256-128": d["keys"][1]["id"]}), "not a listed"),
    (lambda d: d["keys"][2].update(public=d["keys"][3]["public"]), "does not belong"),
    (lambda d: d["keys"][2].pop("private") and d["keys"][2].pop("public"), "needs its public"),
])
def test_bad_key_files_say_why(mutate: Any, match: str) -> None:
    doc = json.loads(json.dumps(DOC))
    mutate(doc)
    with pytest.raises(kr.KeyFileError, match=match) as err:
        kr.parse_keyring(doc)
    for entry in DOC["keys"]:
        assert entry.get("secret", "\0") not in str(err.value)


def test_unreadable_key_files(tmp_path: Path) -> None:
    with pytest.raises(kr.KeyFileError, match="No such file"):
        kr.read_key_file(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{nope")
    with pytest.raises(kr.KeyFileError, match="not JSON"):
        kr.read_key_file(tmp_path / "bad.json")
    with pytest.raises(kr.KeyFileError, match="TOD_KEYS: not JSON"):
        kr.load_keyring(environ={kr.ENV_INLINE: "{"})


def test_bench_prints_figures(capsys: pytest.CaptureFixture[str]) -> None:
    assert secoc_bench.main(["-n", "20"]) == 0
    out = capsys.readouterr().out
    assert "telemetry_hmac_verify_us" in out and "context_ed25519_sign_us" in out


# -- the cached verifier against the verification as first written (the reference) ----------------------------

def _reference_verify(v: secoc.Verifier, msg: Any, stream: str) -> secoc.Verdict:
    """``Verifier.verify`` before its caches (commit 4ce070b), on ``v``'s keyring and freshness state."""
    import hmac as _hmac

    keyring = v.keyring
    assert keyring is not None
    if not msg.HasField("auth"):
        if v.require:
            raise secoc.AuthError("missing", f"{msg.DESCRIPTOR.name} without an authenticator")
        return secoc.UNAUTHENTICATED
    type_name = msg.DESCRIPTOR.full_name
    vid = str(msg.header.vehicle_id)
    bind = secoc.binding(vid, stream)
    auth = msg.auth
    key_id, alg, epoch, tag = str(auth.key_id), str(auth.alg), int(auth.epoch), bytes(auth.tag)
    msg.ClearField("auth")
    want_alg, roles = secoc.POLICY[type_name]
    key = keyring.get(key_id)
    if key is None:
        raise secoc.AuthError("unknown_key", f"key id {key_id[:64]!r} is not held")
    if key.alg != alg or alg != want_alg or key.role not in roles:
        raise secoc.AuthError("unknown_key", f"key {key_id} ({key.role}, {key.alg}) may not sign a "
                                             f"{msg.DESCRIPTOR.name} as {alg[:32]}")
    if len(tag) != secoc.TAG_BYTES[alg]:
        raise secoc.AuthError("bad_tag", f"tag of {len(tag)} bytes, expected {secoc.TAG_BYTES[alg]}")
    data = secoc.auth_input(type_name, bind, key_id, alg, epoch, msg.SerializeToString(deterministic=True))
    if alg == kr.ALG_HMAC:
        if not _hmac.compare_digest(keyring.mac(key, vid, data)[:16], tag):
            raise secoc.AuthError("bad_tag", f"{msg.DESCRIPTOR.name} tag does not verify on {bind}")
    else:
        assert key.public is not None
        try:
            key.public.verify(tag, data)
        except secoc.InvalidSignature:
            raise secoc.AuthError("bad_tag", f"{msg.DESCRIPTOR.name} signature does not verify on {bind}") from None
    h = msg.header
    why = v.freshness.check((bind, key.role), epoch, int(h.seq), float(h.t_sim), int(h.t_wall_ns),
                            repeatable=type_name in secoc.REPEATABLE)
    if why is not None:
        raise secoc.AuthError("stale", f"{bind}: {why}")
    return secoc.Verdict(key.role, key_id)


#: Per type: a field record at its default value (or overridden later) that canonical serialization drops.
_DEFAULT_FIELD = {tod_pb2.ControlCommand: b"\x21" + bytes(8), tod_pb2.Telemetry: b"\x10\x00",
                  tod_pb2.ContextEvent: b"\x62\x00", tod_pb2.Mission: b"\x1a\x00"}


def _reencoded(payload: bytes, cls: Any, sign_on: str) -> list[bytes]:
    """Non-canonical encodings of ``payload``'s message: an explicit default first, the authenticator first (out
    of field order), the header twice (merged) and, signed by a key holder over exactly these non-canonical bytes
    (what a verifier MACing the received bytes would accept and the canonical form rejects), an explicit default."""
    out = [payload, _DEFAULT_FIELD[cls] + payload]
    try:
        m = cls.FromString(payload)
    except Exception:
        return out
    if m.HasField("header"):
        h = m.header.SerializeToString()
        out.append(b"\x0a" + bytes([len(h)]) + h + payload)
    if not m.HasField("auth"):
        return out
    a = m.auth.SerializeToString()
    rec = b"\xf2\x01" + bytes([len(a)]) + a
    if payload.endswith(rec):
        out.append(rec + payload[: -len(rec)])
        key = RING.get(m.auth.key_id)
        if key is not None and key.alg == kr.ALG_HMAC:
            m.ClearField("auth")
            body = _DEFAULT_FIELD[cls] + m.SerializeToString(deterministic=True)
            data = secoc.auth_input(cls.DESCRIPTOR.full_name, secoc.binding(m.header.vehicle_id, sign_on), key.id,
                                    key.alg, int(cls.FromString(payload).auth.epoch), body)
            signed = cls.FromString(payload).auth
            signed.tag = RING.mac(key, m.header.vehicle_id, data)[:16]
            s = signed.SerializeToString()
            out.append(body + b"\xf2\x01" + bytes([len(s)]) + s)
    return out


def _outcome(fn: Any, *args: Any) -> tuple[str, str | None, str | None]:
    try:
        verdict = fn(*args)
    except secoc.AuthError as exc:
        return ("rejected", exc.reason, str(exc))
    return ("accepted", verdict.role, verdict.key_id)


OTHER_RING = kr.parse_keyring(kr.generate())
#: (message maker, signer role, stream signed on, stream received on)
_CASES = [(_cmd, "operator", "cmd/operator", "cmd/vehicle"), (_tel, "vehicle", "telemetry/raw", "telemetry"),
          (_ev, "operator", "context", "context"), (_ev, "infrastructure", "context", "context"),
          (_mission, "operator", "mission", "mission"), (_cmd, "vehicle", "cmd/operator", "cmd/operator"),
          (_tel, "vehicle", "telemetry", "cmd/vehicle")]


@settings(max_examples=400, deadline=None)
@given(data=st.data())
def test_the_cached_verifier_gives_the_reference_verdict_on_every_stream(data: st.DataObject) -> None:
    """A stream of signed, replayed, re-ordered, tampered, re-encoded (non-canonical: fields out of order, an
    explicit default, a duplicated field) and foreign-key messages: the same verdict, reason and detail from the
    cached verifier as from the reference, message by message, and the same freshness state at the end."""
    now = [10**18]
    new = _verifier(require=data.draw(st.booleans()), max_streams=data.draw(st.sampled_from([1, 2, 64])),
                    clock_ns=lambda: now[0])
    ref = _verifier(require=new.require, max_streams=new.freshness.max_streams, clock_ns=lambda: now[0])
    rings = {"vehicle": RING, "operator": RING, "infrastructure": RING}
    signers: dict[tuple[str, int], secoc.Signer] = {}
    sent: list[tuple[bytes, Any, str]] = []
    for _ in range(data.draw(st.integers(1, 30))):
        make, role, sign_on, recv_on = data.draw(st.sampled_from(_CASES))
        action = data.draw(st.sampled_from(["fresh", "fresh", "replay", "tamper", "reencode", "foreign", "plain",
                                            "clock"]))
        if action == "clock":
            now[0] += data.draw(st.sampled_from([10**9, 61 * 10**9, -(3 * 10**9)]))
            continue
        if action == "replay" and sent:
            payload, cls, recv_on = data.draw(st.sampled_from(sent))
        else:
            vid = data.draw(st.sampled_from(["van-1", "van-2"]))
            seq = data.draw(st.integers(0, 40))
            t = data.draw(st.sampled_from([0.0, 1.0, 2.0, 9.0, 30.0]))
            base = make(seq=seq, vid=vid) if make in (_cmd, _tel) else make(seq=seq)
            if make in (_cmd, _tel):
                base.header.t_sim = t
            base.header.t_wall_ns = now[0] + data.draw(st.sampled_from([0, -(10**9), -(120 * 10**9), 5 * 10**9]))
            epoch = data.draw(st.sampled_from([1, 2, 3]))
            ring = OTHER_RING if action == "foreign" else rings[role]
            signer = signers.setdefault((role, epoch), secoc.Signer(RING, role, epoch=epoch)) \
                if action != "foreign" else secoc.Signer(ring, role, epoch=epoch)
            cls = type(base)
            if action == "plain" or not signer.can_sign(cls.DESCRIPTOR.full_name):
                payload = base.SerializeToString()
            else:
                payload = signer.payload(base, sign_on)
            if action == "tamper":
                b = bytearray(payload)
                i = data.draw(st.integers(0, len(b) - 1))
                b[i] ^= 1 << data.draw(st.integers(0, 7))
                payload = bytes(b)
            elif action == "reencode":  # non-canonical bytes of the same message
                payload = data.draw(st.sampled_from(_reencoded(payload, cls, sign_on)))
            sent.append((payload, cls, recv_on))
        try:
            m_new, m_ref = cls.FromString(payload), cls.FromString(payload)
        except Exception:
            continue
        try:
            got = _outcome(new.verify, m_new, recv_on)
        except ValueError as exc:  # a stream without an authenticator: the same error from both
            with pytest.raises(ValueError, match=str(exc)):
                _reference_verify(ref, m_ref, recv_on)
            continue
        assert got == _outcome(_reference_verify, ref, m_ref, recv_on)
        event(f"{got[0]} {got[1]}")
        assert m_new == m_ref  # the authenticator consumed the same way
    assert {k: (s.epoch, s.last_seq, s.newest_t_sim, s.newest_wall_ns, list(s.retired))
            for k, s in new.freshness._streams.items()} == \
        {k: (s.epoch, s.last_seq, s.newest_t_sim, s.newest_wall_ns, list(s.retired))
         for k, s in ref.freshness._streams.items()}


def test_a_gate_with_a_tally_counts_what_it_counts_without() -> None:
    """The same messages (verified, unauthenticated, replayed, tampered, missing) through a gate that counts at
    once and one that keeps a tally until export: the same verdicts, failures, verified counts and observations."""
    import logging

    from prometheus_client import CollectorRegistry

    from tod_common.badinput import RejectCounter

    signer = secoc.Signer(RING, "vehicle")
    payloads = [signer.payload(_tel(seq), "telemetry") for seq in (1, 2, 2, 3)]
    payloads += [_tel(9).SerializeToString()]  # no authenticator
    tampered = _decoded(signer.payload(_tel(10), "telemetry"), tod_pb2.Telemetry)
    tampered.velocity_mps = 9.0
    payloads += [tampered.SerializeToString()]
    runs = []
    for deferred in (False, True):
        reg = CollectorRegistry()
        gate = secoc.AuthGate(secoc.AuthConfig(RING, True), reg, "tod_t", RejectCounter(reg, "tod_t_rejected_total",
                                                                                   logging.getLogger("t")),
                              ("telemetry",), max_streams=16)
        tally = secoc.AuthTally() if deferred else None
        verdicts = []
        for p in payloads:
            try:
                verdicts.append(gate.check(_decoded(p, tod_pb2.Telemetry), "telemetry", tally))
            except secoc.AuthError as exc:
                verdicts.append(exc.reason)
        if tally is not None:
            assert tally.seconds and tally.verified == {"telemetry": 3}
            gate.export(tally)
            assert not tally.seconds and not tally.verified
            gate.export(tally)  # an empty tally adds nothing
        samples = {(s.name, tuple(sorted(s.labels.items()))): s.value for m in reg.collect() for s in m.samples
                   if not s.name.endswith(("_created", "_sum", "_bucket"))}
        runs.append((verdicts, samples))
    assert runs[0] == runs[1]
    verdicts, samples = runs[0]
    assert [v if isinstance(v, str) else v.role for v in verdicts] == ["vehicle", "vehicle", "stale", "vehicle",
                                                                       "missing", "bad_tag"]
    assert samples[("tod_t_auth_verify_seconds_count", ())] == 6
    assert samples[("tod_t_auth_verified_total", (("stream", "telemetry"),))] == 3
