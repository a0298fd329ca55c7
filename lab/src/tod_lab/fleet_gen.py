"""``python -m tod_lab.fleet_gen``: one generator process of ``tod bench fleet``.

It replays its share of the fleet (vehicles ``--first`` .. ``--last - 1`` of ``--vehicles``) at
10 Hz from the recordings file, each vehicle under its own id (the recording's ``seq``) and its own phase
inside the 100 ms tick (vehicle ``i`` at ``i / N`` of the tick, in 5 ms slots, as independent
vans are). Every message is stamped with the wall clock when it is encoded (``t_wall_ns``) and,
with a key file, signed as its publisher role would (:mod:`tod_lab.fleet_wire`). Each vehicle's
mission is put at start (signed with the operator's Ed25519 key) and answered by a queryable, and its
liveliness token ``tod/<v>/alive`` is declared while the generator runs (as vehicle-sim's; partitioned
detectors discover their vehicles by it).

Protocol with the bench: it prints ``ready`` once its publishers and missions are out, then waits
for a line ``go <T0 unix seconds>`` on stdin, publishes from T0 for ``--seconds`` and writes its
figures to ``--stats`` (JSON): messages published by stream, the cumulative count over time, how
late it was on its schedule, the wall time each attacked vehicle's attack started (``attack_start_ns``: the
``t_wall_ns`` stamped on the telemetry of its first attacked tick), every published tick of the attacked
vehicles with the ``seq`` and ``t_wall_ns`` of both messages (``attacked_sent``), its CPU time.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from tod_common.keyring import Keyring, read_key_file
from tod_common.secoc import Signer, new_epoch
from tod_common.zenoh_io import declare_publisher, declare_telemetry_publisher, make_config
from tod_lab import fleet_wire
from tod_operator_sim.mission import to_geojson
from tod_proto import codec, keys, tod_pb2

SLOTS = 20  # per 100 ms tick: 5 ms slots
TICK_S = 0.1


def vehicle_id(i: int) -> str:
    return f"fv{i:05d}"


@dataclass(frozen=True)
class Plan:
    """Which recording vehicle ``i`` replays and from which tick (pure: the bench computes the same)."""

    rec: int
    offset: int
    attacked: bool


def attacked_indices(n: int, n_attacked: int) -> list[int]:
    """``n_attacked`` vehicles spread over the fleet."""
    if n_attacked <= 0 or n <= 0:
        return []
    n_attacked = min(n_attacked, n)
    return sorted({(j * n) // n_attacked + (n // n_attacked) // 2 for j in range(n_attacked)})


def plan(i: int, n: int, recs: list[fleet_wire.Recording], seconds: float, n_attacked: int,
         attack_frac: float = 0.4) -> Plan:
    """Vehicle ``i``'s replay: an attacked recording (the attack ``attack_frac`` of the way into the run) for
    the attacked vehicles, else a clean one from a spread offset."""
    ticks = round(seconds / TICK_S)
    clean = [r for r, rec in enumerate(recs) if rec.attack_tick is None]
    bad = [r for r, rec in enumerate(recs) if rec.attack_tick is not None]
    atk = attacked_indices(n, n_attacked)
    if i in atk and bad:
        r = bad[atk.index(i) % len(bad)]
        at = recs[r].attack_tick
        assert at is not None
        offset = max(0, at - round(attack_frac * ticks))
        return Plan(r, offset, True)
    r = clean[i % len(clean)]
    span = max(1, len(recs[r]) - ticks - 1)
    return Plan(r, (i * 37) % span, False)


class Vehicle:
    def __init__(self, i: int, p: Plan, rec: fleet_wire.Recording, session: Any, keyring: Keyring | None,
                 telemetry_key: str, epoch: int, publishers: str = "services") -> None:
        self.i = i
        self.vid = vehicle_id(i)
        self.plan = p
        self.rec = rec
        self.tel = fleet_wire.StreamEncoder(self.vid, keys.TELEMETRY, "tod.v1.Telemetry", keyring, "vehicle", epoch)
        self.cmd = fleet_wire.StreamEncoder(self.vid, keys.CMD_OPERATOR, "tod.v1.ControlCommand", keyring,
                                            "operator", epoch)
        self.tel_pub = publisher(session, keys.vehicle_key(self.vid, telemetry_key), publishers, telemetry=True)
        self.cmd_pub = publisher(session, keys.vehicle_key(self.vid, keys.CMD_OPERATOR), publishers, telemetry=False)
        #: an attacked vehicle's published ticks ``[k, telemetry seq, its t_wall_ns, command seq, its t_wall_ns]``:
        #: the bench finds the message an alert was raised on by the alert's ``starts_at_wall_ns`` among them
        self.sent: list[tuple[int, int, int, int, int]] | None = [] if p.attacked else None

    def publish(self, k: int) -> int:
        """Tick ``k`` of the run: the telemetry, then the operator's command (2 messages; 0 past the recording)."""
        rk = self.plan.offset + k
        rec = self.rec
        if rk >= len(rec):
            return 0
        t_sim = rec.t_sim[rk]
        tel_ns = time.time_ns()
        self.tel_pub.put(self.tel.encode(rec.telemetry[rk], rec.telemetry_seq[rk], t_sim, tel_ns))
        cmd_ns = time.time_ns()
        self.cmd_pub.put(self.cmd.encode(rec.commands[rk], rec.command_seq[rk], t_sim, cmd_ns))
        if self.sent is not None:
            self.sent.append((k, rec.telemetry_seq[rk], tel_ns, rec.command_seq[rk], cmd_ns))
        return 2

    @property
    def attack_k(self) -> int | None:
        """The run tick at which this vehicle's attack starts (None: clean, or its attack is before the run)."""
        at = self.rec.attack_tick
        return at - self.plan.offset if self.plan.attacked and at is not None and at >= self.plan.offset else None


#: ``--publishers``: as the services (telemetry batched, commands express), every one express (the services
#: before telemetry was batched), every one batched (``--no-express``).
PUBLISHERS = ("services", "express", "batched")


def publisher(session: Any, key: str, mode: str, *, telemetry: bool) -> Any:
    """A blocking publisher of ``key`` as ``mode`` (:data:`PUBLISHERS`) declares it."""
    if mode == "services":
        return declare_telemetry_publisher(session, key) if telemetry else declare_publisher(session, key)
    if mode not in PUBLISHERS:
        raise ValueError(f"publishers mode {mode!r} not in {PUBLISHERS}")
    return declare_publisher(session, key, express=mode == "express")


def _cpu_s() -> float:
    t = os.times()
    return t.user + t.system


def _pct(values: list[float], q: float) -> float:
    if not values:
        return 0.0
    s = sorted(values)
    return s[min(len(s) - 1, int(q * len(s)))]


def run(ns: argparse.Namespace) -> dict[str, Any]:
    recs = fleet_wire.load(ns.recordings)
    keyring = read_key_file(ns.keys_file) if ns.keys_file else None
    epoch = new_epoch()
    telemetry_key = keys.TELEMETRY_RAW if ns.through_mitm else keys.TELEMETRY
    session: Any = zenoh.open(make_config("client", connect=[ns.connect]))
    try:
        mode = "batched" if ns.no_express else ns.publishers
        fleet = [Vehicle(i, p, recs[p.rec], session, keyring, telemetry_key, epoch, mode)
                 for i in range(ns.first, ns.last)
                 for p in (plan(i, ns.vehicles, recs, ns.seconds, ns.attacked, ns.attack_frac),)]
        missions = _missions(fleet, keyring)
        queryable: Any = session.declare_queryable(keys.wildcard(keys.MISSION))
        # answered from the start, while the bench waits for the missions too: a put the router dropped in the
        # start-up burst is asked for by the detector, and went unanswered until the traffic began
        server = MissionServer(queryable, missions)
        server.start()
        # each vehicle's liveliness token, as vehicle-sim declares it (shards discover their vehicles by it); after
        # the queryable: the detector asks a vehicle for its mission when its token appears (declared before, the
        # first asks found no queryable and the missions whose put was lost came with the asks again, 10 s later)
        tokens = [session.liveliness().declare_token(keys.alive_key(v.vid)) for v in fleet]
        if not ns.no_mission_put:
            for v in fleet:
                session.put(keys.vehicle_key(v.vid, keys.MISSION), missions[v.vid])
        print("ready", flush=True)
        line = sys.stdin.readline().split()
        if len(line) != 2 or line[0] != "go":
            return {"error": f"expected 'go <t0>', got {line!r}"}
        t0 = float(line[1])
        slots: list[list[Vehicle]] = [[] for _ in range(SLOTS)]
        for v in fleet:
            slots[(v.i * SLOTS) // ns.vehicles].append(v)
        ticks = round(ns.seconds / TICK_S)
        published = 0
        timeline: list[tuple[float, int]] = []
        late: list[float] = []
        attack_start: dict[str, int] = {}
        cpu0 = _cpu_s()
        while (now := time.time()) < t0:
            time.sleep(min(0.05, t0 - now))
        for k in range(ticks):
            for s, group in enumerate(slots):
                due = t0 + k * TICK_S + s * (TICK_S / SLOTS)
                now = time.time()
                if now < due:
                    time.sleep(due - now)
                else:
                    late.append(now - due)
                if now > t0 + ns.seconds + 1.0:  # hopelessly behind: the run is bounded in time
                    break
                for v in group:
                    sent = v.publish(k)
                    published += sent
                    if sent and v.attack_k == k and v.sent:  # the attack starts as its tick is published
                        attack_start[v.vid] = v.sent[-1][2]
                timeline.append((round(time.time() - t0, 4), published))
        cpu = _cpu_s() - cpu0
        wall = time.time() - t0
        queries = server.stop()
        for token in tokens:
            token.undeclare()
        return {
            "first": ns.first, "last": ns.last, "published": published,
            "published_telemetry": published // 2, "published_commands": published // 2,
            "nominal": 2 * len(fleet) * ticks, "timeline": timeline,
            "late_s": {"p50": _pct(late, 0.5), "p99": _pct(late, 0.99), "max": max(late, default=0.0),
                       "slots_late": len(late), "slots": ticks * SLOTS},
            "attack_start_ns": attack_start,
            "attacked_sent": {v.vid: {"attack_k": v.attack_k, "ticks": v.sent} for v in fleet if v.sent is not None},
            "mission_queries": queries,
            "cpu_s": cpu, "wall_s": wall,
        }
    finally:
        session.close()


class MissionServer:
    """Answers mission queries on its own thread (the queryable's channel, never a Zenoh callback)."""

    def __init__(self, queryable: Any, missions: dict[str, bytes]) -> None:
        self._queryable, self._missions = queryable, missions
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="missions", daemon=True)
        self.queries = 0

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> int:
        """Stop answering and undeclare the queryable; the queries answered."""
        self._stop.set()
        self._thread.join(5.0)
        self._queryable.undeclare()
        return self.queries

    def _run(self) -> None:
        while not self._stop.is_set():
            q = self._queryable.try_recv()
            if q is None:
                self._stop.wait(0.01)
                continue
            self.queries += 1
            vid = keys.parse_vehicle_key(str(q.key_expr), keys.MISSION)
            if vid is not None and vid in self._missions:
                q.reply(keys.vehicle_key(vid, keys.MISSION), self._missions[vid])


def _missions(fleet: list[Vehicle], keyring: Keyring | None) -> dict[str, bytes]:
    signer = Signer(keyring, "operator") if keyring is not None else None
    out = {}
    for v in fleet:
        m = fleet_wire.mission_for(v.rec, v.vid)
        msg = tod_pb2.Mission(header=codec.header(v.vid, 0, 0.0), mission_id=m.mission_id,
                              geojson=json.dumps(to_geojson(m)))
        out[v.vid] = msg.SerializeToString() if signer is None else signer.payload(msg, keys.MISSION)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tod_lab.fleet_gen", description=__doc__)
    p.add_argument("--connect", required=True)
    p.add_argument("--recordings", type=Path, required=True)
    p.add_argument("--vehicles", type=int, required=True, help="fleet size N (phases and attacked vehicles)")
    p.add_argument("--first", type=int, required=True)
    p.add_argument("--last", type=int, required=True)
    p.add_argument("--seconds", type=float, required=True)
    p.add_argument("--attacked", type=int, default=0)
    p.add_argument("--attack-frac", type=float, default=0.4,
                   help="where in the run the attacks of this generator's vehicles start (0..1)")
    p.add_argument("--keys-file", type=Path, default=None)
    p.add_argument("--through-mitm", action="store_true", help="telemetry on telemetry/raw (the MITM relays it)")
    p.add_argument("--no-mission-put", action="store_true")
    p.add_argument("--publishers", choices=PUBLISHERS, default="services",
                   help="services: telemetry batched, commands express (default); express: every publisher express; "
                        "batched: none")
    p.add_argument("--no-express", action="store_true", help="= --publishers batched")
    p.add_argument("--stats", type=Path, required=True)
    ns = p.parse_args(argv)
    out = run(ns)
    ns.stats.write_text(json.dumps(out))
    return 1 if "error" in out else 0


if __name__ == "__main__":
    sys.exit(main())
