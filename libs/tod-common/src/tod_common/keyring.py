"""Key material of the message authentication (:mod:`tod_common.secoc`): the key file, its loading and generation.

A key file is JSON (schema ``tod-keys/1``), mode 0600::

    {"schema": "tod-keys/1",
     "keys": [
       {"id": "operator-hmac-20250101", "role": "operator", "alg": "hmac-sha256-128", "secret": "<base64, 32 bytes>"},
       {"id": "vehicle-hmac-20250101", "role": "vehicle", "alg": "hmac-sha256-128", "secret": "..."},
       {"id": "operator-ed25519-20250101", "role": "operator", "alg": "ed25519",
        "private": "<base64, 32 bytes>", "public": "<base64, 32 bytes>"},
       {"id": "infrastructure-ed25519-20250101", "role": "infrastructure", "alg": "ed25519", ...}],
     "current": {"operator": {"hmac-sha256-128": "operator-hmac-20250101", "ed25519": "operator-ed25519-20250101"},
                 "vehicle": {"hmac-sha256-128": "vehicle-hmac-20250101"},
                 "infrastructure": {"ed25519": "infrastructure-ed25519-20250101"}}}

- An HMAC key (``secret``) is a per-role *master*: the key a message of vehicle ``v`` is
  authenticated with is HKDF-SHA256(master, salt ``tod-secoc/1 hmac``, info ``<key id>/<v>``),
  so every van has its own key without a per-vehicle list (key diversification).
- An Ed25519 key has a ``public`` part (what verifiers need) and, for the signer only, a
  ``private`` seed: a receiver given only public keys can verify but never forge.
- ``current`` names, per role and algorithm, the key new messages are signed with; every
  key listed (current or older) is accepted for verification, which is what rotation needs
  (:func:`rotate` adds new current keys and keeps the old ones).

Loading (:func:`load_keyring`): an explicit path, else ``TOD_KEYS_FILE`` (a path), else
``TOD_KEYS`` (the JSON inline); none of them = authentication off. Pure apart from the file
reads and writes named in each function.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import hmac
import json
import os
import re
import stat
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final, Literal, cast

from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

SCHEMA: Final = "tod-keys/1"
ALG_HMAC: Final = "hmac-sha256-128"
ALG_ED25519: Final = "ed25519"
ALGS: Final = (ALG_HMAC, ALG_ED25519)
Role = Literal["operator", "vehicle", "infrastructure"]
ROLES: Final[tuple[Role, ...]] = ("operator", "vehicle", "infrastructure")
KEY_ID_RE: Final = re.compile(r"[A-Za-z0-9_.-]{1,64}")
#: Environment variables read by :func:`load_keyring` (a path; the JSON inline).
ENV_FILE: Final = "TOD_KEYS_FILE"
ENV_INLINE: Final = "TOD_KEYS"
#: Largest key file accepted (bytes): a file of thousands of rotated keys fits.
MAX_FILE_BYTES: Final = 1024 * 1024
HMAC_MASTER_BYTES: Final = 32
HKDF_SALT: Final = b"tod-secoc/1 hmac"
#: Derived per-vehicle HMAC keys kept (LRU): the derivation costs ~10 us, a 10 Hz stream hits the cache.
DERIVED_CACHE: Final = 8192
#: What :func:`generate` makes: (role, algorithm) pairs. Commands and telemetry are high rate (HMAC);
#: missions and context events must not be forgeable by their receivers (Ed25519).
GENERATED: Final[tuple[tuple[Role, str], ...]] = (
    ("operator", ALG_HMAC), ("vehicle", ALG_HMAC), ("operator", ALG_ED25519), ("infrastructure", ALG_ED25519))


class KeyFileError(ValueError):
    """A key file (or ``TOD_KEYS``) that cannot be used; the message says why (never a secret)."""


@dataclass(frozen=True, slots=True)
class Key:
    id: str
    role: Role
    alg: str
    #: HMAC: the role's master secret. Ed25519: None (see ``private`` / ``public``).
    secret: bytes | None = None
    private: Ed25519PrivateKey | None = None
    public: Ed25519PublicKey | None = None

    @property
    def can_sign(self) -> bool:
        return self.secret is not None if self.alg == ALG_HMAC else self.private is not None


class Keyring:
    """The keys a process holds, by id, and the current signing key per role and algorithm (thread-safe)."""

    def __init__(self, keys: Mapping[str, Key], current: Mapping[tuple[str, str], str]) -> None:
        self.keys = dict(keys)
        self.current = dict(current)
        self._derived: OrderedDict[tuple[str, str], bytes] = OrderedDict()
        self._macs: OrderedDict[tuple[str, str], Any] = OrderedDict()  # keyed HMAC-SHA256 states, copied per use
        self._lock = threading.Lock()

    def get(self, key_id: str) -> Key | None:
        return self.keys.get(key_id)

    def signing_key(self, role: str, alg: str) -> Key | None:
        """The current key of ``role`` for ``alg`` if this keyring can sign with it."""
        kid = self.current.get((role, alg))
        key = self.keys.get(kid) if kid is not None else None
        return key if key is not None and key.can_sign else None

    def hmac_key(self, key: Key, vehicle_id: str) -> bytes:
        """The per-vehicle HMAC key derived from ``key`` (an HMAC master), cached."""
        ck = (key.id, vehicle_id)
        with self._lock:
            got = self._derived.get(ck)
            if got is not None:
                self._derived.move_to_end(ck)
                return got
        assert key.secret is not None, "not an HMAC key"
        derived = derive_hmac_key(key.secret, key.id, vehicle_id)
        with self._lock:
            self._derived[ck] = derived
            while len(self._derived) > DERIVED_CACHE:
                self._derived.popitem(last=False)
        return derived

    def mac(self, key: Key, vehicle_id: str, data: bytes) -> bytes:
        """HMAC-SHA256 of ``data`` under the per-vehicle key of ``key`` (the keyed state is cached, so a
        message costs one copy and the hashing of ``data``)."""
        ck = (key.id, vehicle_id)
        with self._lock:
            state = self._macs.get(ck)
            if state is not None:
                self._macs.move_to_end(ck)
        if state is None:
            state = hmac.new(self.hmac_key(key, vehicle_id), digestmod=hashlib.sha256)
            with self._lock:
                self._macs[ck] = state
                while len(self._macs) > DERIVED_CACHE:
                    self._macs.popitem(last=False)
        h = state.copy()
        h.update(data)
        return h.digest()

    def ids(self) -> list[str]:
        return sorted(self.keys)


def symmetric_only(ring: Keyring) -> Keyring:
    """The HMAC keys of ``ring`` (what an insider of the link holds: never an Ed25519 signing key)."""
    keys = {k: v for k, v in ring.keys.items() if v.alg == ALG_HMAC}
    return Keyring(keys, {ra: kid for ra, kid in ring.current.items() if kid in keys})


def derive_hmac_key(master: bytes, key_id: str, vehicle_id: str) -> bytes:
    """HKDF-SHA256(master, salt ``tod-secoc/1 hmac``, info ``<key id>/<vehicle id>``), 32 bytes."""
    return HKDF(algorithm=hashes.SHA256(), length=32, salt=HKDF_SALT,
                info=f"{key_id}/{vehicle_id}".encode()).derive(master)


# -- parsing ---------------------------------------------------------------------------------------

def _b64(entry: Mapping[str, Any], name: str, kid: str, size: int) -> bytes | None:
    raw = entry.get(name)
    if raw is None:
        return None
    if not isinstance(raw, str):
        raise KeyFileError(f"key {kid!r}: {name} must be a base64 string")
    try:
        data = base64.b64decode(raw, validate=True)
    except (binascii.Error, ValueError):
        raise KeyFileError(f"key {kid!r}: {name} is not valid base64") from None
    if len(data) != size:
        raise KeyFileError(f"key {kid!r}: {name} must be {size} bytes, not {len(data)}")
    return data


def _key(entry: Any, index: int) -> Key:
    if not isinstance(entry, dict):
        raise KeyFileError(f"keys[{index}] must be an object")
    kid, role, alg = entry.get("id"), entry.get("role"), entry.get("alg")
    if not isinstance(kid, str) or KEY_ID_RE.fullmatch(kid) is None:
        raise KeyFileError(f"keys[{index}].id must match {KEY_ID_RE.pattern}")
    if role not in ROLES:
        raise KeyFileError(f"key {kid!r}: role must be one of {', '.join(ROLES)}")
    if alg not in ALGS:
        raise KeyFileError(f"key {kid!r}: alg must be one of {', '.join(ALGS)}")
    unknown = set(entry) - {"id", "role", "alg", "secret", "private", "public", "created"}
    if unknown:
        raise KeyFileError(f"key {kid!r}: unknown fields {', '.join(sorted(unknown))}")
    if alg == ALG_HMAC:
        if "private" in entry or "public" in entry:
            raise KeyFileError(f"key {kid!r}: an HMAC key has a secret, not private/public")
        secret = _b64(entry, "secret", kid, HMAC_MASTER_BYTES)
        if secret is None:
            raise KeyFileError(f"key {kid!r}: an HMAC key needs its secret")
        return Key(kid, cast(Role, role), alg, secret=secret)
    if "secret" in entry:
        raise KeyFileError(f"key {kid!r}: an Ed25519 key has private/public, not a secret")
    seed, pub = _b64(entry, "private", kid, 32), _b64(entry, "public", kid, 32)
    private = Ed25519PrivateKey.from_private_bytes(seed) if seed is not None else None
    public: Ed25519PublicKey | None
    if pub is not None:
        public = Ed25519PublicKey.from_public_bytes(pub)
        if private is not None and private.public_key().public_bytes_raw() != pub:
            raise KeyFileError(f"key {kid!r}: public does not belong to private")
    elif private is not None:
        public = private.public_key()
    else:
        raise KeyFileError(f"key {kid!r}: an Ed25519 key needs its public (and, to sign, its private) part")
    return Key(kid, cast(Role, role), alg, private=private, public=public)


def parse_keyring(doc: Any) -> Keyring:
    """A :class:`Keyring` from the decoded JSON of a key file (:class:`KeyFileError` when invalid)."""
    if not isinstance(doc, dict) or doc.get("schema") != SCHEMA:
        raise KeyFileError(f"not a key file: expected an object with \"schema\": \"{SCHEMA}\"")
    entries = doc.get("keys")
    if not isinstance(entries, list) or not entries:
        raise KeyFileError("keys must be a non-empty list")
    keys: dict[str, Key] = {}
    for i, entry in enumerate(entries):
        k = _key(entry, i)
        if k.id in keys:
            raise KeyFileError(f"duplicate key id {k.id!r}")
        keys[k.id] = k
    cur = doc.get("current", {})
    if not isinstance(cur, dict):
        raise KeyFileError("current must be an object {role: {alg: key id}}")
    current: dict[tuple[str, str], str] = {}
    for role, by_alg in cur.items():
        if role not in ROLES or not isinstance(by_alg, dict):
            raise KeyFileError(f"current: {str(role)[:40]!r} is not a role with an {{alg: key id}} object")
        for alg, kid in by_alg.items():
            ck = keys.get(kid) if isinstance(kid, str) else None
            if ck is None or ck.role != role or ck.alg != alg:
                raise KeyFileError(f"current {role}/{str(alg)[:40]}: {str(kid)[:64]!r} is not a listed {alg} key "
                                   f"of that role")
            current[(role, alg)] = kid
    return Keyring(keys, current)


def read_key_file(path: Path) -> Keyring:
    try:
        size = path.stat().st_size
        if size > MAX_FILE_BYTES:
            raise KeyFileError(f"{path}: larger than {MAX_FILE_BYTES} bytes")
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise KeyFileError(f"{path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise KeyFileError(f"{path}: not UTF-8") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise KeyFileError(f"{path}: not JSON ({exc.msg} at line {exc.lineno})") from None
    try:
        return parse_keyring(doc)
    except KeyFileError as exc:
        raise KeyFileError(f"{path}: {exc}") from None


def load_keyring(path: Path | None = None, environ: Mapping[str, str] | None = None) -> Keyring | None:
    """The keyring of ``path``, else of ``$TOD_KEYS_FILE``, else of ``$TOD_KEYS`` (inline JSON); None = auth off."""
    env = os.environ if environ is None else environ
    if path is None and env.get(ENV_FILE):
        path = Path(env[ENV_FILE])
    if path is not None:
        return read_key_file(path)
    inline = env.get(ENV_INLINE)
    if not inline:
        return None
    try:
        doc = json.loads(inline)
    except json.JSONDecodeError as exc:
        raise KeyFileError(f"{ENV_INLINE}: not JSON ({exc.msg})") from None
    try:
        return parse_keyring(doc)
    except KeyFileError as exc:
        raise KeyFileError(f"{ENV_INLINE}: {exc}") from None


def mode_warning(path: Path) -> str | None:
    """A warning when a key file is readable by group or others (it holds secrets), else None."""
    try:
        mode = path.stat().st_mode
    except OSError:
        return None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        return f"key file {path} is accessible by group/others (mode {stat.S_IMODE(mode):o}); chmod 600 it"
    return None


# -- generation and rotation -----------------------------------------------------------------------

def _new_entry(role: Role, alg: str, kid: str, rand: Callable[[int], bytes]) -> dict[str, str]:
    created = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    if alg == ALG_HMAC:
        return {"id": kid, "role": role, "alg": alg, "created": created,
                "secret": base64.b64encode(rand(HMAC_MASTER_BYTES)).decode()}
    priv = Ed25519PrivateKey.from_private_bytes(rand(32))
    return {"id": kid, "role": role, "alg": alg, "created": created,
            "private": base64.b64encode(priv.private_bytes_raw()).decode(),
            "public": base64.b64encode(priv.public_key().public_bytes_raw()).decode()}


def _fresh_id(role: str, alg: str, taken: set[str], rand: Callable[[int], bytes]) -> str:
    short = "hmac" if alg == ALG_HMAC else "ed25519"
    while True:
        kid = f"{role}-{short}-{rand(4).hex()}"
        if kid not in taken:
            return kid


def generate(rand: Callable[[int], bytes] = os.urandom) -> dict[str, Any]:
    """A new key file document: one current key per :data:`GENERATED` (role, algorithm)."""
    return rotate({"schema": SCHEMA, "keys": [], "current": {}}, rand)


def rotate(doc: Mapping[str, Any], rand: Callable[[int], bytes] = os.urandom,
           roles: tuple[Role, ...] = ROLES) -> dict[str, Any]:
    """``doc`` plus a new current key for each :data:`GENERATED` pair of ``roles``; older keys are kept
    (still accepted for verification, no longer used to sign)."""
    keys = [dict(k) for k in doc.get("keys", [])]
    current: dict[str, dict[str, str]] = {r: dict(a) for r, a in dict(doc.get("current", {})).items()}
    taken = {str(k.get("id")) for k in keys}
    for role, alg in GENERATED:
        if role not in roles:
            continue
        kid = _fresh_id(role, alg, taken, rand)
        taken.add(kid)
        keys.append(_new_entry(role, alg, kid, rand))
        current.setdefault(role, {})[alg] = kid
    out = {"schema": SCHEMA, "keys": keys, "current": current}
    parse_keyring(out)  # what we write must load
    return out


def public_only(doc: Mapping[str, Any]) -> dict[str, Any]:
    """``doc`` without the Ed25519 private keys (for receivers that must verify missions and context
    events but never sign them). HMAC secrets stay: an HMAC receiver needs the key it verifies with."""
    keys = [{k: v for k, v in dict(e).items() if k != "private"} for e in doc.get("keys", [])]
    signable = {str(e.get("id")) for e in keys if e.get("alg") == ALG_HMAC}
    current = {r: {a: kid for a, kid in dict(by).items() if kid in signable}
               for r, by in dict(doc.get("current", {})).items()}
    return {"schema": SCHEMA, "keys": keys, "current": {r: by for r, by in current.items() if by}}


def write_key_file(path: Path, doc: Mapping[str, Any], *, overwrite: bool = False) -> None:
    """Write ``doc`` to ``path`` with mode 0600 (created so; never readable by others, even briefly)."""
    write_secret_file(path, json.dumps(doc, indent=2) + "\n", overwrite=overwrite)


def write_secret_file(path: Path, text: str, *, overwrite: bool = True) -> None:
    """Write ``text`` to ``path`` created with mode 0600 (``FileExistsError`` if it exists and not ``overwrite``)."""
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
    fd = os.open(path, flags, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, text.encode())
    finally:
        os.close(fd)


def describe(keyring: Keyring) -> list[dict[str, Any]]:
    """Ids, roles, algorithms, which are current and which can sign: never a secret."""
    current = set(keyring.current.values())
    return [{"id": k.id, "role": k.role, "alg": k.alg, "current": k.id in current, "can_sign": k.can_sign}
            for k in sorted(keyring.keys.values(), key=lambda k: (k.role, k.alg, k.id))]
