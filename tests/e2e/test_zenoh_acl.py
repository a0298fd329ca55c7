"""Zenoh TLS, mutual TLS and access control on loopback, with certificates from ``tod certs generate``.

A real Zenoh router (a Python session in router mode, the Zenoh of the compose image)
listens on ``tls/127.0.0.1:<free port>`` with mutual TLS and the *shipped* access
control of deploy/zenoh/zenohd.json5; clients connect with the role certificates
``tod certs`` wrote into tmp_path. What is shown: without a client certificate (or with
one another CA signed, or over plain TCP) nothing connects; a client of one role cannot
publish on another role's keys (the subscriber of a role allowed to read them never
receives it) while the owner can; a vehicle's own identity is confined to its own keys;
only ``attack-control`` gets answers from ``tod/mitm/**``.
"""

from __future__ import annotations

import json
import stat
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
from helpers import wait_until

from tod_cli.certs import certs_main
from tod_common.zenoh_io import ROLES, TlsFiles, acl_config, connected, free_port, make_config

ROOT = Path(__file__).resolve().parents[2]
ZENOHD_CONFIG = ROOT / "deploy" / "zenoh" / "zenohd.json5"
V = "van-1"


def shipped_acl() -> dict[str, Any]:
    """deploy/zenoh/zenohd.json5's access control plus the identity of vehicle ``V`` (tod certs --vehicle)."""
    acl: dict[str, Any] = json.loads(zenoh.Config.from_file(str(ZENOHD_CONFIG)).get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    own = acl_config([V])
    for section in ("rules", "subjects", "policies"):
        known = {item["id"] for item in acl[section]}
        acl[section] += [item for item in own[section] if item["id"] not in known]
    return acl


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("pki") / "certs"
    assert certs_main(["generate", "--out", str(out), "--vehicle", V, "--days", "2"]) == 0
    return out


def files(certs: Path, name: str) -> TlsFiles:
    return TlsFiles(str(certs / "ca.crt"), str(certs / f"{name}.crt"), str(certs / f"{name}.key"))


@pytest.fixture(scope="module")
def router(certs: Path) -> Iterator[str]:
    endpoint = f"tls/127.0.0.1:{free_port()}"
    session = zenoh.open(make_config("router", listen=[endpoint], tls=files(certs, "router"), acl=shipped_acl()))
    try:
        yield endpoint
    finally:
        session.close()  # type: ignore[no-untyped-call]


def client_config(endpoint: str, tls: TlsFiles | None, timeout_ms: int = 3000) -> zenoh.Config:
    conf = make_config("client", connect=[endpoint], tls=tls)
    conf.insert_json5("connect/timeout_ms", str(timeout_ms))  # fail, do not retry for ever
    return conf


@pytest.fixture(scope="module")
def clients(router: str, certs: Path) -> Iterator[dict[str, Any]]:
    sessions = {name: zenoh.open(client_config(router, files(certs, name)))
                for name in (*ROLES, f"vehicle.{V}")}
    try:
        yield sessions
    finally:
        for s in sessions.values():
            s.close()


class Collector:
    def __init__(self) -> None:
        self.items: list[tuple[str, bytes]] = []

    def __call__(self, sample: Any) -> None:  # appends only (the Zenoh callback rule)
        self.items.append((str(sample.key_expr), sample.payload.to_bytes()))

    def payloads(self) -> list[bytes]:
        return [p for _, p in list(self.items)]


def exchange(writers: dict[str, Any], key: str, allowed: str, denied: list[str], reader: Collector) -> None:
    """Each denied writer puts, then the allowed one, round after round, until the allowed one's puts
    arrived 10 times: a denied put sent before them would have arrived too."""
    n = 0
    while reader.payloads().count(allowed.encode()) < 10 and n < 400:
        for who in denied:
            writers[who].put(key, who.encode())
        writers[allowed].put(key, allowed.encode())
        n += 1
        time.sleep(0.02)
    assert reader.payloads().count(allowed.encode()) >= 10, f"{allowed} never got through on {key}"
    leaked = {p.decode() for p in reader.payloads()} - {allowed}
    assert not leaked, f"{sorted(leaked)} published on {key} past the ACL"


# -- the certificates ------------------------------------------------------------------------------


def test_tod_certs_writes_private_keys_0600_and_role_common_names(certs: Path) -> None:
    for name in ("ca", "router", *ROLES, f"vehicle.{V}"):
        assert stat.S_IMODE((certs / f"{name}.key").stat().st_mode) == 0o600, name
        assert stat.S_IMODE((certs / f"{name}.crt").stat().st_mode) == 0o644, name
    assert stat.S_IMODE(certs.stat().st_mode) == 0o700
    for role in (*ROLES, f"vehicle.{V}"):
        cert = x509.load_pem_x509_certificate((certs / f"{role}.crt").read_bytes())
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == role
        eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert list(eku) == [ExtendedKeyUsageOID.CLIENT_AUTH]
    router = x509.load_pem_x509_certificate((certs / "router.crt").read_bytes())
    san = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert {"zenohd", "localhost"} <= set(san.get_values_for_type(x509.DNSName))
    assert {str(ip) for ip in san.get_values_for_type(x509.IPAddress)} >= {"127.0.0.1", "::1"}


def test_tod_certs_never_overwrites_without_force(certs: Path, capsys: pytest.CaptureFixture[str]) -> None:
    before = (certs / "ca.key").read_bytes()
    assert certs_main(["generate", "--out", str(certs)]) == 2
    assert "--force" in capsys.readouterr().err
    assert (certs / "ca.key").read_bytes() == before
    assert certs_main(["generate", "--out", str(certs), "--vehicle", "../x"]) == 2


# -- TLS and mutual TLS ------------------------------------------------------------------------------


@pytest.mark.e2e
def test_a_role_certificate_connects(router: str, clients: dict[str, Any]) -> None:
    for name, session in clients.items():
        assert wait_until(lambda s=session: connected(s)), f"{name} is not connected to the router"


@pytest.mark.e2e
def test_a_client_without_a_certificate_cannot_connect(router: str, certs: Path, tmp_path: Path) -> None:
    # trusts the router (the CA) but presents no client certificate: the router refuses the handshake
    conf = make_config("client", connect=[router])
    conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(certs / "ca.crt")))
    conf.insert_json5("connect/timeout_ms", "3000")
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf)
    # a certificate of another CA, even with a role's common name, is refused as well
    other = tmp_path / "other"
    assert certs_main(["generate", "--out", str(other)]) == 0
    rogue = TlsFiles(str(certs / "ca.crt"), str(other / "operator.crt"), str(other / "operator.key"))
    with pytest.raises(zenoh.ZError):
        zenoh.open(client_config(router, rogue))
    # and plain TCP on the TLS port gets nowhere
    with pytest.raises(zenoh.ZError):
        zenoh.open(client_config(router.replace("tls/", "tcp/"), None))


# -- access control by role ---------------------------------------------------------------------------


@pytest.mark.e2e
def test_only_the_vehicle_publishes_its_raw_telemetry(clients: dict[str, Any]) -> None:
    got = Collector()
    sub = clients["mitm"].declare_subscriber("tod/*/telemetry/raw", got)  # the relay reads it
    try:
        time.sleep(0.3)
        exchange(clients, f"tod/{V}/telemetry/raw", "vehicle", ["operator", "detector", "infrastructure"], got)
    finally:
        sub.undeclare()


@pytest.mark.e2e
def test_a_vehicle_identity_is_confined_to_its_own_keys(clients: dict[str, Any]) -> None:
    got = Collector()
    sub = clients["mitm"].declare_subscriber("tod/*/telemetry/raw", got)
    try:
        time.sleep(0.3)
        exchange(clients, f"tod/{V}/telemetry/raw", f"vehicle.{V}", [], got)
        got.items.clear()
        exchange(clients, "tod/van-2/telemetry/raw", "vehicle", [f"vehicle.{V}"], got)
    finally:
        sub.undeclare()


@pytest.mark.e2e
def test_only_the_detector_publishes_alerts_and_only_the_relay_delivers_commands(clients: dict[str, Any]) -> None:
    alerts, delivered, context = Collector(), Collector(), Collector()
    subs = [clients["operator"].declare_subscriber("tod/*/alerts", alerts),
            clients["vehicle"].declare_subscriber("tod/*/cmd/vehicle", delivered),
            clients["detector"].declare_subscriber("tod/*/context", context)]
    try:
        time.sleep(0.3)
        exchange(clients, f"tod/{V}/alerts", "detector", ["mitm", "vehicle", "infrastructure"], alerts)
        exchange(clients, f"tod/{V}/cmd/vehicle", "mitm", ["operator", "detector"], delivered)
        # context: the operator and the infrastructure may, the relay (a forger) and the vehicle may not
        exchange(clients, f"tod/{V}/context", "infrastructure", ["mitm", "vehicle"], context)
    finally:
        for s in subs:
            s.undeclare()


@pytest.mark.e2e
def test_only_attack_control_reaches_the_mitm_queryable(clients: dict[str, Any]) -> None:
    queryable = clients["mitm"].declare_queryable("tod/mitm/**", lambda q: q.reply("tod/mitm/status", b"{}"))
    try:
        time.sleep(0.3)

        def answers(who: str) -> int:
            return sum(1 for r in clients[who].get("tod/mitm/status", timeout=1.0) if r.ok is not None)

        assert wait_until(lambda: answers("attack-control") == 1)
        for who in ("operator", "vehicle", "detector", "infrastructure"):
            assert answers(who) == 0, f"{who} reached tod/mitm/**"
    finally:
        queryable.undeclare()


@pytest.mark.e2e
def test_only_detectors_join_a_shard_group(router: str, certs: Path, clients: dict[str, Any]) -> None:
    """A detector's shard token reaches another detector's liveliness subscriber (partitioned detectors); a token
    another role declares on the group's keys never does (nobody can fake a member and take vehicles over)."""
    watcher = zenoh.open(client_config(router, files(certs, "detector")))
    seen = Collector()
    sub = watcher.liveliness().declare_subscriber("tod/detector/shard/g/*", seen, history=True)
    tokens: list[Any] = []
    try:
        time.sleep(0.3)
        for who in ("operator", "vehicle", "mitm", "infrastructure", f"vehicle.{V}"):
            tokens.append(clients[who].liveliness().declare_token(f"tod/detector/shard/g/{who.replace('.', '-')}"))
        for member in ("detector", "detector-2"):  # declared after the denied ones: they would have arrived first
            tokens.append(clients["detector"].liveliness().declare_token(f"tod/detector/shard/g/{member}"))
        members = lambda: {k.rsplit("/", 1)[1] for k, _ in list(seen.items)}  # noqa: E731
        assert wait_until(lambda: {"detector", "detector-2"} <= members()), members()
        assert members() == {"detector", "detector-2"}, members()
    finally:
        for t in tokens:
            t.undeclare()
        sub.undeclare()
        watcher.close()
