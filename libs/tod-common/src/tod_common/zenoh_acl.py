"""Zenoh access control of the PCADS mesh: who may publish, subscribe, query and answer what (pure).

The router enforces it (``access_control`` of its config) on every client transport;
a client is identified by the common name of its TLS client certificate (mutual TLS,
``tod certs generate``). ``default_permission`` is ``deny``: a message type on a key
that no rule of the client's role grants is dropped by the router, silently for the
sender, so a subscriber of another role never receives it.

Roles (certificate common names) and what they may do, ``*`` being any vehicle:

============== ====================================================================
operator       put ``tod/*/cmd/operator``, ``tod/*/mission``, ``tod/*/context``;
               answer mission queries (queryable ``tod/*/mission``); subscribe
               ``tod/*/telemetry``, ``tod/*/context``, ``tod/*/alerts``
vehicle        the fleet simulator: put ``tod/*/telemetry/raw``, liveliness token
               ``tod/*/alive``; subscribe ``tod/*/cmd/vehicle``, ``tod/*/mission``;
               query ``tod/*/mission``
vehicle.<id>   one real vehicle: the same on its own ``tod/<id>/...`` keys only
mitm           the relay: subscribe ``tod/*/cmd/operator``, ``tod/*/telemetry/raw``;
               put ``tod/*/cmd/vehicle``, ``tod/*/telemetry``; answer ``tod/mitm/**``
detector       subscribe ``tod/*/cmd/operator``, ``tod/*/telemetry``, ``tod/*/context``,
               ``tod/*/mission``, liveliness ``tod/*/alive``; query ``tod/*/mission``;
               put ``tod/*/alerts``; liveliness token and subscriber
               ``tod/detector/shard/**`` (partitioned detectors' membership)
infrastructure put and subscribe ``tod/*/context``
attack-control query ``tod/mitm/**`` (arming attacks over Zenoh; the REST path has its token)
============== ====================================================================

The MITM's ``context_forge`` profile publishes on ``tod/*/context``: under this ACL
the router drops it (an outsider on the bus cannot forge context any more); the
evaluation of that profile runs without the ACL, or with ``mitm_forges_context``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

ROLES = ("operator", "vehicle", "mitm", "detector", "infrastructure", "attack-control")

_PUT = (("put", "ingress"),)
_SUB = (("declare_subscriber", "ingress"), ("put", "egress"))
_QUERY = (("query", "ingress"), ("reply", "egress"))
_QUERYABLE = (("declare_queryable", "ingress"), ("query", "egress"), ("reply", "ingress"))
_TOKEN = (("liveliness_token", "ingress"),)
_LIVELINESS_SUB = (("declare_liveliness_subscriber", "ingress"), ("liveliness_token", "egress"),
                   ("liveliness_query", "ingress"), ("reply", "egress"))

#: Liveliness tokens of the partitioned detectors' members (tod_detector.sharding.TOKEN_PREFIX).
SHARD_TOKENS = "tod/detector/shard/**"

Grant = tuple[tuple[tuple[str, str], ...], tuple[str, ...]]


def vehicle_identity(vehicle_id: str) -> str:
    """The certificate common name of one vehicle's own identity: ``vehicle.<id>``."""
    from tod_proto import keys  # the key contract (tod-common does not depend on tod-proto at import)

    if not keys.valid_vehicle_id(vehicle_id):
        raise ValueError(f"invalid vehicle id {vehicle_id[:80]!r}")
    return f"vehicle.{vehicle_id}"


def _k(vehicle: str, stream: str) -> str:
    from tod_proto import keys

    return f"{keys.ROOT}/{vehicle}/{stream}"


def _vehicle_grants(v: str) -> list[Grant]:
    from tod_proto import keys

    return [(_PUT, (_k(v, keys.TELEMETRY_RAW),)), (_TOKEN, (_k(v, keys.ALIVE),)),
            (_SUB, (_k(v, keys.CMD_VEHICLE), _k(v, keys.MISSION))), (_QUERY, (_k(v, keys.MISSION),))]


def role_grants(mitm_forges_context: bool = False) -> dict[str, list[Grant]]:
    """What each role of :data:`ROLES` may do: (message, flow) pairs on key expressions."""
    from tod_proto import keys

    w = "*"
    mitm_puts = [_k(w, keys.CMD_VEHICLE), _k(w, keys.TELEMETRY)]
    if mitm_forges_context:
        mitm_puts.append(_k(w, keys.CONTEXT))
    return {
        "operator": [(_PUT, (_k(w, keys.CMD_OPERATOR), _k(w, keys.MISSION), _k(w, keys.CONTEXT))),
                     (_QUERYABLE, (_k(w, keys.MISSION),)),
                     (_SUB, (_k(w, keys.TELEMETRY), _k(w, keys.CONTEXT), _k(w, keys.ALERTS)))],
        "vehicle": _vehicle_grants(w),
        "mitm": [(_SUB, (_k(w, keys.CMD_OPERATOR), _k(w, keys.TELEMETRY_RAW))), (_PUT, tuple(mitm_puts)),
                 (_QUERYABLE, (f"{keys.MITM_PREFIX}/**",))],
        "detector": [(_SUB, (_k(w, keys.CMD_OPERATOR), _k(w, keys.TELEMETRY), _k(w, keys.CONTEXT),
                             _k(w, keys.MISSION))),
                     (_LIVELINESS_SUB, (_k(w, keys.ALIVE), SHARD_TOKENS)), (_TOKEN, (SHARD_TOKENS,)),
                     (_QUERY, (_k(w, keys.MISSION),)),
                     (_PUT, (_k(w, keys.ALERTS),))],
        "infrastructure": [(_PUT, (_k(w, keys.CONTEXT),)), (_SUB, (_k(w, keys.CONTEXT),))],
        "attack-control": [(_QUERY, (f"{keys.MITM_PREFIX}/**",))],
    }


def acl_config(vehicles: Sequence[str] = (), *, mitm_forges_context: bool = False) -> dict[str, Any]:
    """The router's ``access_control`` section: default deny, one subject per role (certificate common
    name), one rule per (role, message, flow) and key set, one policy per role; plus a ``vehicle.<id>``
    identity for each of ``vehicles``."""
    grants = role_grants(mitm_forges_context)
    for v in vehicles:
        grants[vehicle_identity(v)] = _vehicle_grants(v)
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for role, role_rules in grants.items():
        ids = []
        for n, (pairs, key_exprs) in enumerate(role_rules):
            for message, flow in pairs:
                rid = f"{role}-{n}-{message}-{flow}"
                rules.append({"id": rid, "messages": [message], "flows": [flow], "permission": "allow",
                              "key_exprs": list(key_exprs)})
                ids.append(rid)
        subjects.append({"id": f"cn-{role}", "cert_common_names": [role]})
        policies.append({"id": f"policy-{role}", "rules": ids, "subjects": [f"cn-{role}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def render_json5(acl: dict[str, Any], indent: str = "  ") -> str:
    """``access_control: {...},`` for a zenohd json5 file, one rule / subject / policy per line."""
    out = [f"{indent}access_control: {{", f"{indent}  enabled: {json.dumps(acl['enabled'])},",
           f"{indent}  default_permission: {json.dumps(acl['default_permission'])},"]
    for section in ("rules", "subjects", "policies"):
        out.append(f"{indent}  {section}: [")
        out += [f"{indent}    {json.dumps(item)}," for item in acl[section]]
        out.append(f"{indent}  ],")
    out.append(f"{indent}}},")
    return "\n".join(out)


if __name__ == "__main__":  # python -m tod_common.zenoh_acl [VEHICLE ...]: the section of deploy/zenoh/zenohd.json5
    import sys

    print(render_json5(acl_config(sys.argv[1:])))
