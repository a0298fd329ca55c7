"""``tod bench fleet --shards K`` (K >= 2): the fleet load test on K partitioned detectors, one killed mid-run.

The traffic of :mod:`tod_lab.bench_fleet` (same recordings, generators, router, auth) into K real
``python -m tod_detector`` processes of one shard group (``--shard-group bench --shard-member shard-<j>``,
``--shard-adopt-grace-s 5``) sharing one SQLite store (WAL) in the run directory. Before the traffic the bench
waits until every shard sees K members and the missions are installed (each by its owner). The generators
(at least 2) attack a few vehicles (default 1 %, 4..10): the first half of the generators' at 10 % of the run,
the second half's at 60 %. At 30 % the shard owning the first attacked vehicle (the *victim*, so it stored
alerts before) is killed with SIGKILL. The survivors' ``/api/v1/vehicles`` is then polled every 0.2 s: the
takeover is complete when every vehicle the victim owned shows, on a survivor, a telemetry sample sent after
the kill (``last_seen`` is the sample's own wall stamp). Only the detector phase runs (no ceiling, no naive
baseline: ``tod bench fleet`` without ``--shards`` measures those).

JSON (``--json F`` / ``--print-json``): ``label``, ``vehicles``, ``seconds``, ``msg_rate_nominal``, ``auth``,
``detector_source``, ``machine``, ``generator`` and ``wall_s`` as :mod:`tod_lab.bench_fleet`, and ``shards``:

=====================================  ===================================================================
field                                  meaning
=====================================  ===================================================================
``shards.k``, ``members``              K and the member ids
``shards.victim``, ``kill_at_s``       the killed member and when (s after the traffic started)
``shards.missions_installed``          missions the shards accepted before the traffic (of N; waited for at
                                       most 30 s, ``missions_install_s``; the rest are fetched by their
                                       owners at the vehicles' first telemetry)
``shards.per_shard[]``                 per member: ``owns_by_hash`` (the vehicles rendezvous hashing gives
                                       it among all K), ``owned_before_kill`` (vehicles with live state just
                                       before the kill), ``owned_at_end``, ``accepted`` (telemetry +
                                       commands; the victim's as last read before the kill),
                                       ``skipped`` (messages of other shards' vehicles,
                                       ``tod_detector_shard_skipped_messages_total``: late ones after a
                                       release, a shard subscribing to its own vehicles only),
                                       ``subscribed`` (``tod_detector_shard_subscribed_vehicles`` at the end,
                                       the victim's before the kill), ``rejected_by_cause``, ``cpu_pct`` (of
                                       one core, over its share of the run), ``cpu_us_per_accepted`` (its CPU
                                       time over that share per accepted message, the whole process's),
                                       ``rss_mb`` (peak), ``killed``
``shards.offered``                     messages the generators published (telemetry + commands)
``shards.accepted``                    the sum of ``per_shard[].accepted``
``shards.lost``                        offered - accepted: the victim's queue and what was sent to it after
                                       its last metrics read, plus what nobody handled during the takeover
``shards.takeover``                    ``vehicles`` (the victim owned), ``taken_over`` (handled again by a
                                       survivor), ``takeover_s`` (kill -> the poll that saw the last of them
                                       handled again; an upper bound, resolution ``poll_s`` + one REST call;
                                       None if not complete by the end of the traffic), ``membership_s``
                                       (kill -> every survivor's ``tod_detector_shard_members`` is K - 1),
                                       ``missions_reinstalled`` (of those vehicles, with a mission on a
                                       survivor at the end), ``survivors_queue_at_kill`` (their ingest
                                       queue depth just before the kill: a survivor handles a message sent
                                       after the kill only once its queue ahead of it is done, so the
                                       takeover is the membership change plus the survivor's ingest lag)
``shards.alerts``                      ``stored_before_kill`` (alerts in the store at the kill), ``lost`` (of
                                       those, missing at the end: 0 expected), ``firing_left_by_dead_shard``
                                       (episode alerts of the victim's vehicles still firing, last updated
                                       before the kill, at the end: 0 expected once the grace period passed),
                                       ``inherited`` (the survivors' ``tod_detector_shard_inherited_alerts_total``
                                       by outcome), ``attacked``/``detected``/``latency_s`` (as bench_fleet's
                                       ``detector.alerts``), ``victims_attacked_after_kill`` and
                                       ``victims_detected_after_kill`` (the victim's attacked vehicles whose
                                       attack started after the kill, and of those the ones alerted)
``shards.lag_hist_s``                  the survivors' ingest lag histogram p50/p99 (merged, whole process;
                                       ``clipped``: p99 beyond its last bucket, 2.5 s)
=====================================  ===================================================================
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import secrets
import shutil
import signal
import sqlite3
import sys
import time
from datetime import datetime
from pathlib import Path
from typing import Any

import httpx

from tod_cli.metrics import histogram_summary
from tod_common.zenoh_io import free_port
from tod_detector.sharding import EPISODE_KINDS, owner
from tod_lab import fleet_gen, fleet_wire
from tod_lab.bench_fleet import (
    STREAMS,
    AlertTap,
    Options,
    Proc,
    _alert_latency,
    _gen_stats,
    _gen_summary,
    _generators,
    _go,
    _progress,
    _r,
    _status,
    _wait,
    by_label,
    metric,
    missions_installed,
    parse_metrics,
    prepare_run_dir,
    proc_cpu_s,
    proc_rss_mb,
    run_header,
    start_router,
)

GROUP = "bench"
TAKEOVER_POLL_S = 0.2
GRACE_S = 5.0
#: The wait for the missions put at start (a put the router dropped is fetched by its owner at the vehicle's
#: first telemetry: the run goes on).
MISSIONS_WAIT_S = 30.0


def _ts(text: str | None) -> float | None:
    return None if text is None else datetime.fromisoformat(text.replace("Z", "+00:00")).timestamp()


def _vehicles(http: httpx.Client, url: str) -> dict[str, dict[str, Any]]:
    r = http.get(f"{url}/api/v1/vehicles")
    r.raise_for_status()
    return {v["vehicle_id"]: v for v in r.json()["items"]}


def _store(db: Path) -> dict[str, dict[str, Any]]:
    """Every alert in the shared SQLite store (read-only connection), by id."""
    conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=10.0)
    try:
        return {str(i): json.loads(b) for i, b in conn.execute("SELECT id, body FROM alerts")}
    finally:
        conn.close()


#: When the victim is killed, and where the attacks start: the first half of the generators' vehicles before the
#: kill (their alerts are stored by their owners, the victim's among them), the second half after it.
KILL_AT = 0.3
ATTACK_FRACS = (0.1, 0.6)


def run(opts: Options, kill_at_frac: float = KILL_AT) -> dict[str, Any]:
    t_start = time.monotonic()
    load_before = os.getloadavg()
    rd = prepare_run_dir(opts, "tod-shards-")
    own_dir, run_dir, keys_path, ring, env_keys = rd.own, rd.path, rd.keys_path, rd.ring, rd.env_keys
    n = opts.vehicles
    n_attacked = opts.attacked if opts.attacked >= 0 else min(10, max(4, n // 100))
    opts = dataclasses.replace(opts, generators=max(2, opts.generators or math.ceil(n / 1000)))
    out = run_header(opts, load_before, through_mitm=False)
    procs: list[Proc] = []
    with _progress(opts) as prog:
        task = prog.add_task("recording drives", total=None, info="")
        recs = fleet_wire.record(seconds=max(opts.seconds + 40.0, fleet_wire.ATTACK_AT_S + opts.seconds) + 5.0)
        fleet_wire.self_check(recs, ring)
        recs_path = run_dir / "recordings.pickle"
        fleet_wire.save(recs, recs_path)
        prog.update(task, total=1, completed=1, description="recorded drives", info=f"{len(recs)} drives")
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        procs.append(start_router(run_dir, endpoint))
        try:
            out["shards"], out["generator"] = _phase(opts, prog, run_dir, endpoint, recs_path, keys_path, env_keys,
                                                     n_attacked, procs, kill_at_frac)
        finally:
            for p in reversed(procs):
                p.stop()
    out["machine"]["loadavg_after"] = [round(x, 2) for x in os.getloadavg()]
    out["wall_s"] = round(time.monotonic() - t_start, 1)
    out["run_dir"] = None if own_dir else str(run_dir)
    if own_dir:
        shutil.rmtree(run_dir, ignore_errors=True)
    return out


def _phase(opts: Options, prog: Any, run_dir: Path, endpoint: str, recs_path: Path, keys_path: Path | None,
           env_keys: dict[str, str], n_attacked: int, procs: list[Proc],
           kill_at_frac: float) -> tuple[dict[str, Any], dict[str, Any]]:
    n, k = opts.vehicles, opts.shards
    members = [f"shard-{j}" for j in range(k)]
    fleet = [fleet_gen.vehicle_id(i) for i in range(n)]
    own = {m: {v for v in fleet if owner(v, members) == m} for m in members}
    attacked = [fleet_gen.vehicle_id(i) for i in fleet_gen.attacked_indices(n, n_attacked)]
    victim = owner(attacked[0], members) if attacked else members[-1]
    assert victim is not None
    db = run_dir / "alerts.sqlite"
    urls: dict[str, str] = {}
    dets: dict[str, Proc] = {}
    for m in members:
        api = free_port()
        urls[m] = f"http://127.0.0.1:{api}"
        dets[m] = Proc(m, [sys.executable, "-m", "tod_detector", "--connect", endpoint, "--api-port", str(api),
                           "--db", str(db), "--max-vehicles", str(max(1000, n + 100)), "--shard-group", GROUP,
                           "--shard-member", m, "--shard-adopt-grace-s", str(GRACE_S)],
                       run_dir, env={**env_keys, "TOD_DETECTOR_TOKEN": secrets.token_urlsafe(24),
                                     "TOD_DETECTOR_TOKEN_FILE": "", "TOD_DETECTOR_LOG_LEVEL": "WARNING"})
        procs.append(dets[m])
    http = httpx.Client(timeout=5.0)

    def samples(m: str) -> Any:
        return parse_metrics(http.get(f"{urls[m]}/metrics").text)

    for m in members:
        _wait(lambda m=m: _status(http, f"{urls[m]}/readyz") == 200, 60, f"{m} ready", dets[m])
    for m in members:
        _wait(lambda m=m: metric(samples(m), "tod_detector_shard_members") == k, 30, f"{m} sees {k} members",
              dets[m])
    survivors = [m for m in members if m != victim]
    tap = AlertTap(endpoint)
    try:
        task = prog.add_task("shards: starting generators", total=None, info="")
        gens = _generators(opts, run_dir, endpoint, recs_path, keys_path, "detector", n_attacked, ATTACK_FRACS)
        procs.extend(p for p, _ in gens)
        prog.update(task, description="shards: missions", total=n, completed=0)
        t_missions = time.monotonic()
        deadline = t_missions + MISSIONS_WAIT_S
        installed = 0.0
        while time.monotonic() < deadline:
            installed = sum(missions_installed(http, urls[m]) for m in members)
            prog.update(task, completed=installed, info=f"{installed:.0f}/{n} installed")
            if installed >= n:
                break
            time.sleep(0.5)
        missions_s = time.monotonic() - t_missions
        base = {m: samples(m) for m in members}
        alerts_before = len(tap.got)
        t0 = _go(gens)
        cpu0: dict[str, float] = {}
        cpu: dict[str, float] = {}
        rss = dict.fromkeys(members, 0.0)
        kill_at = t0 + kill_at_frac * opts.seconds
        end = t0 + opts.seconds
        prog.update(task, description=f"shards: {n} vehicles on {k} shards", total=opts.seconds, completed=0)
        while (now := time.time()) < kill_at:
            if not cpu0 and now >= t0:
                cpu0 = {m: proc_cpu_s(dets[m].pid) for m in members}
            for m in members:
                if not dets[m].alive():
                    raise RuntimeError(f"{m} died; see {dets[m].log_path}")
                rss[m] = max(rss[m], proc_rss_mb(dets[m].pid))
            prog.update(task, completed=max(0.0, now - t0), info=f"kill {victim} at {kill_at - t0:.1f} s")
            time.sleep(0.25)
        owned_before = {m: set(_vehicles(http, urls[m])) for m in members}
        queue_at_kill = {m: int(metric(samples(m), "tod_detector_queue_depth")) for m in survivors}
        victim_final = samples(victim)
        cpu[victim] = proc_cpu_s(dets[victim].pid) - cpu0.get(victim, 0.0)
        before_ids = set(_store(db))
        t_kill = time.time()
        os.kill(dets[victim].pid, signal.SIGKILL)
        dets[victim].proc.wait(timeout=10)
        taken: dict[str, float] = {}
        membership_s: float | None = None
        takeover_s: float | None = None
        lost_vehicles = own[victim]
        while (now := time.time()) < end:
            if membership_s is None and all(metric(samples(m), "tod_detector_shard_members") == k - 1
                                            for m in survivors):
                membership_s = time.time() - t_kill
            if takeover_s is None:
                for m in survivors:
                    for vid, v in _vehicles(http, urls[m]).items():
                        seen = _ts(v.get("last_seen"))
                        if vid in lost_vehicles and vid not in taken and seen is not None and seen > t_kill:
                            taken[vid] = time.time() - t_kill
                if len(taken) == len(lost_vehicles):
                    takeover_s = max(taken.values(), default=0.0)
            for m in survivors:
                rss[m] = max(rss[m], proc_rss_mb(dets[m].pid))
            prog.update(task, completed=now - t0, info=f"taken over {len(taken)}/{len(lost_vehicles)}")
            time.sleep(TAKEOVER_POLL_S if takeover_s is None else 0.5)
        for m in survivors:
            cpu[m] = proc_cpu_s(dets[m].pid) - cpu0.get(m, 0.0)
        gstats = _gen_stats(gens, timeout=opts.seconds + 30)
        for p, _ in gens:
            procs.remove(p)
        time.sleep(min(opts.drain_s, GRACE_S + 1.0))  # the survivors drain; the inherited alerts' grace ends
        final = {m: samples(m) for m in survivors}
        final[victim] = victim_final
        owned_end = {m: set(_vehicles(http, urls[m])) for m in survivors}
        missions = sum(1 for m in survivors for vid, v in _vehicles(http, urls[m]).items()
                       if vid in lost_vehicles and v.get("mission_id"))
        texts = [http.get(f"{urls[m]}/metrics").text for m in survivors]
    finally:
        tap.close()
        http.close()
    store = _store(db)
    offered = sum(g["published"] for g in gstats)
    span = max(1e-9, opts.seconds)
    per_shard: list[dict[str, Any]] = []
    for m in members:
        def delta(name: str, m: str = m, **labels: str) -> float:
            return metric(final[m], name, **labels) - metric(base[m], name, **labels)
        causes = {c: int(v - by_label(base[m], "tod_detector_rejected_messages_total", "reason").get(c, 0.0))
                  for c, v in by_label(final[m], "tod_detector_rejected_messages_total", "reason").items()}
        share = (t_kill - t0) if m == victim else span
        n_acc = int(sum(delta("tod_detector_messages_total", stream=s, result="accepted") for s in STREAMS))
        per_shard.append({
            "member": m, "killed": m == victim, "owns_by_hash": len(own[m]),
            "owned_before_kill": len(owned_before[m]), "owned_at_end": len(owned_end.get(m, ())),
            "accepted": n_acc, "skipped": int(delta("tod_detector_shard_skipped_messages_total")),
            "subscribed": int(metric(final[m], "tod_detector_shard_subscribed_vehicles")),
            "rejected_by_cause": {c: v for c, v in causes.items() if v > 0},
            "cpu_pct": round(100 * cpu.get(m, 0.0) / max(1e-9, share), 1),
            "cpu_us_per_accepted": round(1e6 * cpu.get(m, 0.0) / max(1, n_acc), 1), "rss_mb": round(rss[m], 1)})
    accepted = sum(int(p["accepted"]) for p in per_shard)
    t_kill_iso_s = t_kill
    after_kill = [vid for vid in lost_vehicles if vid in attacked]
    starts: dict[str, int] = {}
    for g in gstats:
        starts.update(g["attack_start_ns"])
    late_victims = [v for v in after_kill if starts.get(v, 0) / 1e9 > t_kill]
    lat = _alert_latency(tap.got[alerts_before:], gstats, n)
    firing_left = [a for a in store.values() if a["vehicle_id"] in lost_vehicles and a["kind"] in EPISODE_KINDS
                   and a["status"] == "firing" and (_ts(a["updated_at"]) or 0.0) <= t_kill_iso_s]
    inherited = {o: int(sum(metric(final[m], "tod_detector_shard_inherited_alerts_total", outcome=o)
                            for m in survivors)) for o in ("loaded", "continued", "resolved")}
    hist = histogram_summary("\n".join(texts), "tod_detector_ingest_lag_seconds") or {}
    result = {
        "k": k, "members": members, "victim": victim, "kill_at_s": round(t_kill - t0, 2),
        "missions_installed": int(installed), "missions_install_s": round(missions_s, 1),
        "per_shard": per_shard, "offered": offered, "accepted": accepted, "lost": offered - accepted,
        "takeover": {"vehicles": len(lost_vehicles), "taken_over": len(taken), "takeover_s": _r(takeover_s, 3),
                     "membership_s": _r(membership_s, 3), "poll_s": TAKEOVER_POLL_S,
                     "missions_reinstalled": missions, "survivors_queue_at_kill": queue_at_kill},
        "alerts": {"stored_before_kill": len(before_ids), "lost": len(before_ids - set(store)),
                   "firing_left_by_dead_shard": len(firing_left), "inherited": inherited,
                   "attacked": lat["attacked"], "detected": lat["detected"], "latency_s": lat["latency_s"],
                   "victims_attacked_after_kill": len(late_victims),
                   "victims_detected_after_kill": sum(1 for v in late_victims if v in lat["per_vehicle"])},
        "lag_hist_s": {"p50": _r(hist.get("p50")), "p99": _r(hist.get("p99")),
                       "clipped": bool(hist) and (hist.get("p99") or 0.0) >= 2.5},
    }
    return result, _gen_summary(gstats, opts.seconds)


def render(out: dict[str, Any]) -> str:
    s, g = out["shards"], out.get("generator", {})
    t, a = s["takeover"], s["alerts"]
    lines = [f"fleet {out['vehicles']} vehicles x {out['seconds']:g} s on {s['k']} shards, auth "
             f"{'on' if out['auth'] else 'off'}; load average {out['machine']['loadavg_before']} -> "
             f"{out['machine'].get('loadavg_after')}"]
    if g:
        lines.append(f"  generator: {g['processes']} process(es), {g['published']}/{g['nominal']} published, "
                     f"{g['cpu_pct']} % CPU")
    for p in s["per_shard"]:
        lines.append(f"  {p['member']}{' (killed)' if p['killed'] else ''}: owned {p['owned_before_kill']} -> "
                     f"{p['owned_at_end']}, accepted {p['accepted']}, skipped {p['skipped']}, "
                     f"subscribed {p.get('subscribed')}, rejected {p['rejected_by_cause']}, CPU {p['cpu_pct']} % "
                     f"({p.get('cpu_us_per_accepted')} us per accepted message), RSS {p['rss_mb']} MB")
    lines += [
        f"  offered {s['offered']}, accepted {s['accepted']}, lost {s['lost']} (the killed shard's queue and "
        "the takeover)",
        f"  kill -9 {s['victim']} at {s['kill_at_s']} s: membership {t['membership_s']} s, takeover of "
        f"{t['taken_over']}/{t['vehicles']} vehicles {t['takeover_s']} s (poll {t['poll_s']} s), missions "
        f"reinstalled {t['missions_reinstalled']}; survivors' queue at the kill {t['survivors_queue_at_kill']}, "
        f"their ingest lag p50 {s['lag_hist_s']['p50']} p99 {s['lag_hist_s']['p99']} s"
        f"{' (clipped)' if s['lag_hist_s']['clipped'] else ''}",
        f"  alerts: {a['stored_before_kill']} stored before the kill, {a['lost']} lost, "
        f"{a['firing_left_by_dead_shard']} left firing by the dead shard, inherited {a['inherited']}; attacks "
        f"detected {a['detected']}/{a['attacked']} (after the kill on its vehicles: "
        f"{a['victims_detected_after_kill']}/{a['victims_attacked_after_kill']})",
    ]
    return "\n".join(lines)
