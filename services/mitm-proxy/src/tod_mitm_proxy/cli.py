"""``tod attack ...``: start, stop, list FDI attacks on a running MITM proxy (its REST API).

Examples::

    tod attack start --vehicle van-1 --profile pulse --magnitude 90 --duration 2 --trigger turn_start
    tod attack start --vehicle van-1 --profile maneuver_swap --magnitude 360 --duration 6
        --trigger at_time --at 40
    tod attack start --vehicle van-1 --profile custom --waveform 0:0,0.5:120,1.5:120,2:0 --stealth
    tod attack start --vehicle van-1 --channel brake --profile pulse --magnitude-pct 40 --trigger turn_start
    tod attack start --vehicle van-1 --profile drift --magnitude 60 --max-rate 1.5 --duration 60 --stealth
    tod attack start --vehicle van-1 --profile health_spoof --magnitude 120 --trigger mid_turn --hold 10
    tod attack start --vehicle van-1 --profile context_forge --carrier bias --magnitude 200 --forge-kind weather
    tod attack start --spec attack.json          # an AttackSpec (or - for stdin): snake_case JSON,
                                                 # the proto3 JSON mapping, or binary tod.v1.AttackSpec
    tod attack list
    tod attack status
    tod attack stop atk-1                          # or: tod attack stop --all

The URL comes from ``--url``, else ``TOD_MITM_URL``, else http://127.0.0.1:8082.
Writes (start, stop) send ``Authorization: Bearer <token>``, the token read from
``--token-file``, else ``TOD_MITM_TOKEN``, else the file named by ``TOD_MITM_TOKEN_FILE``
(the proxy's own variables; never a command-line value, which ``ps`` would show);
reads send it too when there is one. A token over plain http to a host other than
loopback draws a warning (anyone on the path can read it).
Exit codes: 0 ok, 1 rejected by the proxy (problem details printed; 401/403 with a hint
about the token), 2 bad usage, an invalid spec (checked locally first, same rules as the
proxy) or an unusable token, 3 proxy unreachable.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

import httpx

from tod_common.tokens import TokenConfigError, token_config
from tod_mitm_proxy import specwire
from tod_mitm_proxy.attacks import CHANNELS, FORGE_KINDS, PROFILES, SHAPES, SPOOF_CONFIGS, AttackSpec, valid_id
from tod_mitm_proxy.specwire import SpecError

DEFAULT_URL = "http://127.0.0.1:8082"
EXIT_OK, EXIT_REJECTED, EXIT_USAGE, EXIT_UNREACHABLE = 0, 1, 2, 3


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tod attack", description="Control FDI attacks on the running MITM proxy")
    p.add_argument("--url", default=os.environ.get("TOD_MITM_URL", DEFAULT_URL), help="MITM REST API base URL")
    p.add_argument("--timeout", type=float, default=5.0, help="HTTP timeout in seconds")
    p.add_argument("--json", action="store_true", help="print the raw JSON responses")
    p.add_argument("--token-file", type=Path,
                   help="file holding the proxy's bearer token (default: $TOD_MITM_TOKEN, else $TOD_MITM_TOKEN_FILE)")
    sub = p.add_subparsers(dest="cmd", required=True)

    s = sub.add_parser("start", help="arm an attack")
    s.add_argument(
        "--spec",
        help="AttackSpec file ('-' = stdin): snake_case JSON, proto3 JSON mapping or binary tod.v1.AttackSpec; "
        "other flags override its fields",
    )
    s.add_argument("--id", help="attack id (default: assigned by the proxy, atk-<n>)")
    s.add_argument("--vehicle", dest="vehicle_id")
    s.add_argument("--profile", choices=PROFILES)
    s.add_argument("--channel", choices=CHANNELS, help="the command field attacked (default steering)")
    s.add_argument("--carrier", choices=SHAPES,
                   help="adaptive profiles: the FDI waveform they carry on the channel (default pulse)")
    s.add_argument("--magnitude", dest="magnitude_deg", type=float, help="epsilon, degrees of steering wheel")
    s.add_argument("--magnitude-pct", dest="magnitude_pct", type=float,
                   help="epsilon, percent of pedal (channel accelerator or brake)")
    s.add_argument("--duration", dest="duration_s", type=float, help="window length, sim seconds (default 2)")
    s.add_argument("--trigger", choices=("now", "at_time", "turn_start", "mid_turn"))
    s.add_argument("--at", dest="t_sim", type=float, help="sim time: trigger time for at_time, earliest for turns")
    s.add_argument("--period", dest="period_s", type=float, help="sine period, seconds")
    s.add_argument("--waveform", help="custom profile: 't:offset,t:offset,...' or a JSON file of [t, offset] pairs")
    s.add_argument("--max-rate", dest="max_rate", type=float,
                   help="drift: rate cap, deg/s on the steering (default 2), %%/s on a pedal (default 1)")
    s.add_argument("--hold", dest="spoof_hold_s", type=float,
                   help="adaptive profiles: keep the telemetry/context spoof this long after the window, s")
    s.add_argument("--fault", dest="spoof_fault", help="health_spoof: the fault reported (default per channel)")
    s.add_argument("--config", dest="spoof_config", choices=SPOOF_CONFIGS,
                   help="config_spoof: the drivetrain config reported (default unknown)")
    s.add_argument("--forge-kind", dest="forge_kind", choices=FORGE_KINDS,
                   help="context_forge: kind of the forged context event (default weather)")
    s.add_argument("--radius", dest="forge_radius_m", type=float,
                   help="context_forge: radius of the forged event around the vehicle, m (default 150)")
    s.add_argument("--stealth", action="store_true", default=None, help="also rewrite the telemetry echo")
    s.add_argument("--direction", choices=("absolute", "with", "oppose"),
                   help="sign of --magnitude relative to the turn at the trigger (default absolute)")

    sub.add_parser("list", help="list attacks (finished ones included)")
    sub.add_parser("status", help="relay counters and attacks")
    st = sub.add_parser("stop", help="stop attacks")
    st.add_argument("ids", nargs="*", metavar="ID")
    st.add_argument("--all", action="store_true", help="stop every live attack")
    return p


def _parse_waveform(text: str) -> list[list[float]]:
    path = Path(text)
    if path.suffix == ".json" or path.is_file():
        data = json.loads(path.read_text(encoding="utf-8"))
        if not isinstance(data, list):
            raise ValueError("waveform file must hold a JSON list of [t_rel_s, offset_deg] pairs")
        return [[float(a), float(b)] for a, b in data]
    points: list[list[float]] = []
    for part in text.split(","):
        t, sep, off = part.strip().partition(":")
        if not sep:
            raise ValueError(f"waveform point {part!r} is not t:offset")
        points.append([float(t), float(off)])
    return points


def build_spec(ns: argparse.Namespace) -> AttackSpec:
    """The AttackSpec described by ``start`` flags (raises OSError / ValueError / SpecError)."""
    body: dict[str, Any] = {}
    if ns.spec:
        data = sys.stdin.buffer.read() if ns.spec == "-" else Path(ns.spec).read_bytes()
        body.update(specwire.body_from_bytes(data))
    for name in ("id", "vehicle_id", "profile", "channel", "carrier", "magnitude_deg", "magnitude_pct",
                 "duration_s", "period_s", "stealth", "direction", "spoof_hold_s", "spoof_fault", "spoof_config",
                 "forge_kind", "forge_radius_m"):
        value = getattr(ns, name)
        if value is not None:
            body[name] = value
    if ns.max_rate is not None:  # the rate field of the channel (as given or from --spec)
        pedal = body.get("channel", "steering") != "steering"
        body["max_rate_pct_s" if pedal else "max_rate_deg_s"] = ns.max_rate
    if ns.trigger is not None or ns.t_sim is not None:
        trig = dict(body.get("trigger") or {})
        if ns.trigger is not None:
            trig["kind"] = ns.trigger
        if ns.t_sim is not None:
            trig["t_sim"] = ns.t_sim
        body["trigger"] = trig
    if ns.waveform is not None:
        body["waveform"] = _parse_waveform(ns.waveform)
    return specwire.validate(body)  # the proxy's rules exactly


def read_token(token_file: Path | None, environ: dict[str, str] | None = None) -> str | None:
    """The bearer token to send: ``--token-file``, else ``TOD_MITM_TOKEN`` / ``TOD_MITM_TOKEN_FILE``
    (validated like the proxy does; raises TokenConfigError)."""
    env = dict(os.environ if environ is None else environ)
    if token_file is not None:
        env.pop("TOD_MITM_TOKEN", None)
        env["TOD_MITM_TOKEN_FILE"] = str(token_file)
    env.pop("TOD_MITM_INSECURE_NO_TOKEN", None)  # the server's opt-out, meaningless for a client
    token = token_config("mitm", env).token
    return None if token is None else token.decode()


def _exposed(url: str) -> bool:
    """Whether a token sent to ``url`` would cross a network in clear text."""
    u = httpx.URL(url)
    return u.scheme == "http" and u.host not in ("127.0.0.1", "localhost", "::1")


def _print_problem(resp: httpx.Response) -> None:
    try:
        p = resp.json()
    except ValueError:
        print(f"error: HTTP {resp.status_code}: {resp.text[:500]}", file=sys.stderr)
        return
    print(f"error: HTTP {resp.status_code} {p.get('title', '')}: {p.get('detail', '')}", file=sys.stderr)
    for e in p.get("errors", [])[:20]:
        print(f"  {e.get('name')}: {e.get('reason')}", file=sys.stderr)
    if resp.status_code in (401, 403):
        print("  hint: the proxy's token goes in TOD_MITM_TOKEN, TOD_MITM_TOKEN_FILE or --token-file",
              file=sys.stderr)


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.2f}"
    return str(v)


def _table(attacks: list[dict[str, Any]]) -> str:
    cols = ("id", "vehicle_id", "profile", "channel", "state", "t_start", "t_end", "stealth", "modified", "spoofed")
    rows = [[_fmt(a.get(c)) for c in cols] for a in attacks]
    widths = [max(len(c), *(len(r[i]) for r in rows)) if rows else len(c) for i, c in enumerate(cols)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(cols, widths, strict=True))]
    lines += ["  ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)) for r in rows]
    return "\n".join(lines)


def attack_main(argv: list[str]) -> int:
    try:
        ns = _parser().parse_args(argv)
    except SystemExit as exc:
        return int(exc.code) if isinstance(exc.code, int) else EXIT_USAGE
    try:
        spec = build_spec(ns) if ns.cmd == "start" else None
    except SpecError as exc:
        print("error: invalid attack specification", file=sys.stderr)
        for err in exc.errors:
            print(f"  {err['field']}: {err['message']}", file=sys.stderr)
        return EXIT_USAGE
    except (OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if ns.cmd == "stop" and not ns.ids and not ns.all:
        print("error: give attack ids or --all", file=sys.stderr)
        return EXIT_USAGE
    if ns.cmd == "stop" and any(not valid_id(i) for i in ns.ids):
        print("error: attack ids match [A-Za-z0-9_-]{1,64}", file=sys.stderr)
        return EXIT_USAGE

    try:
        token = read_token(ns.token_file)
    except TokenConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    base = ns.url.rstrip("/")
    headers = {"Authorization": f"Bearer {token}"} if token is not None else {}
    try:
        if token is not None and _exposed(base):
            print(f"warning: sending the bearer token in clear text to {base}", file=sys.stderr)
        with httpx.Client(base_url=base, timeout=ns.timeout, headers=headers) as client:
            return _run(client, ns, spec)
    except httpx.HTTPError as exc:
        print(f"error: cannot reach the MITM proxy at {base}: {exc}", file=sys.stderr)
        return EXIT_UNREACHABLE


def _run(client: httpx.Client, ns: argparse.Namespace, spec: AttackSpec | None) -> int:
    if ns.cmd == "start":
        assert spec is not None
        r = client.post("/api/v1/attacks", json=spec.model_dump(mode="json", exclude_none=True))
        if r.status_code != 201:
            _print_problem(r)
            return EXIT_REJECTED
        a = r.json()
        print(json.dumps(a, indent=2) if ns.json else f"{a['id']} {a['state']} ({a['profile']} on {a['vehicle_id']})")
        return EXIT_OK
    if ns.cmd in ("list", "status"):
        r = client.get("/api/v1/attacks" if ns.cmd == "list" else "/api/v1/status")
        if r.status_code != 200:
            _print_problem(r)
            return EXIT_REJECTED
        doc = r.json()
        if ns.json:
            print(json.dumps(doc, indent=2))
        else:
            if ns.cmd == "status":
                print(
                    f"forwarded={doc['forwarded']} modified={doc['modified']} "
                    f"telemetry_rewritten={doc.get('telemetry_rewritten', 0)} active={doc.get('active', 0)}"
                )
            print(_table(doc["attacks"]))
        return EXIT_OK
    # stop
    if ns.all:
        r = client.delete("/api/v1/attacks")
        if r.status_code != 200:
            _print_problem(r)
            return EXIT_REJECTED
        stopped = r.json()["stopped"]
        print(json.dumps(r.json(), indent=2) if ns.json else f"stopped {len(stopped)} attack(s)")
        return EXIT_OK
    rc = EXIT_OK
    for attack_id in ns.ids:
        r = client.delete(f"/api/v1/attacks/{attack_id}")
        if r.status_code != 200:
            _print_problem(r)
            rc = EXIT_REJECTED
            continue
        a = r.json()
        print(json.dumps(a, indent=2) if ns.json else f"{a['id']} {a['state']}")
    return rc


def main() -> int:
    return attack_main(sys.argv[1:])


if __name__ == "__main__":
    sys.exit(main())
