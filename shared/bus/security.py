"""The secure profile of the swarm network: a certificate authority, one certificate, key and user/password per
service instance, mutual TLS on every link, and an access-control list on the router made from the stream table.

Every service instance has one identity, `<role>/<instance>` (`planner/cf1`, `map-server/main`, `router/base`).
It is the common name of the instance's certificate *and* the user name of its credential; the router's ACL
subjects require both, so a certificate and a password of two different instances match no subject at all.

The folder that `marvel security init DIR` writes (keys and credentials are mode 0600):

    DIR/
      manifest.json             what was made: identities, the router's host names, validity [days]
      ca.pem                    the CA certificate: every host needs it
      ca.key                    the CA private key: only where certificates are issued (`marvel security add`);
                                keep it off the swarm's hosts
      <role>/<instance>/        one folder per instance; a host gets only the folders of what it runs
        cert.pem                certificate, CN <role>/<instance>, signed by the CA
        key.pem                 its private key
        credential.json         {"user": "<role>/<instance>", "password": "..."}
      router/<name>/            a router's folder has, besides the above:
        users.txt               the user:password dictionary of every instance (the router checks logins)
        acl.json5               the access-control list generated from `Streams.all()`

Use it:

    >>> make_authority("lab-sec", instances=default_instances(["cf1", "cf2"]), hosts=["10.0.0.1"])  # doctest: +SKIP
    >>> secure_config_entries("lab-sec", "planner", "cf1", router=False)[0][0]  # doctest: +SKIP
    'transport/link/tls'

What the ACL enforces (default permission deny, checked on the router's ingress): a role writes (puts) only the
streams whose `writers` name it, a `scoped` role only its own instance's keys; only a queryable stream's writers
declare its queryable and reply to it; an instance declares only its own liveliness token (a bridge also the
`alive/drone/*` tokens of its drones). Subscriptions, queries and everything the router forwards stay allowed.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
import re
import secrets
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from shared.bus.keys import check_id
from shared.bus.streams import Stream, Streams
from shared.errors import ConfigError

Identity = tuple[str, str]
"""A service instance: (role, instance id), e.g. ("planner", "cf1")."""

ACL_LOG_TARGET = "zenoh::net::routing::interceptor::access_control"
"""The zenoh log target whose TRACE events name every ACL decision ("... is unauthorized to Put (ingress) on
KEY"); zenoh 1.10 logs denials at no higher level."""

ROUTER_LOG_FILTER = f"error,{ACL_LOG_TARGET}=trace"
"""The RUST_LOG default of a secured router: errors, plus every ACL decision (denials included)."""

ALL_MESSAGES = ("put", "delete", "declare_subscriber", "query", "reply", "declare_queryable", "liveliness_token",
                "declare_liveliness_subscriber", "liveliness_query")
"""Every message type zenoh's ACL filters."""

READ_MESSAGES = ("declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query")
"""Message types that only read: allowed to every identity."""

FIXED_INSTANCES: tuple[Identity, ...] = (
    ("router", "base"), ("map-server", "main"), ("arbiter", "main"), ("sensor-sim", "main"), ("bridge", "sim"),
    ("bridge", "crazyflie"), ("operator", "cli"))
"""The instances every secured swarm has, besides its launchers, monitors and planners."""

CA_DAYS = 3650
"""Validity of the CA certificate [days]."""

_SLASHED = re.compile(r"^([a-z0-9_-]{1,32})/([a-z0-9_-]{1,32})$")


def identity_name(role: str, instance: str) -> str:
    """The identity string of an instance: its certificate's CN and its user name.

    >>> identity_name("planner", "cf1")
    'planner/cf1'
    """
    return f"{check_id(role, 'role')}/{check_id(instance, 'instance id')}"


def parse_identity(text: str) -> Identity:
    """`role/instance` -> (role, instance).

    >>> parse_identity("planner/cf5")
    ('planner', 'cf5')

    Raises:
        ConfigError: not `role/instance` with both parts ids (`[a-z0-9_-]{1,32}`).
    """
    m = _SLASHED.match(text.strip())
    if m is None:
        raise ConfigError(f"instance {text!r}: use ROLE/INSTANCE, e.g. planner/cf5 (lower-case a-z, 0-9, '_', '-')")
    return m.group(1), m.group(2)


def default_instances(team: Iterable[str], launchers: Iterable[str] = ("main",),
                      monitors: Iterable[str] = ("main",)) -> list[Identity]:
    """Every instance of a swarm: the fixed ones, one launcher per host name, the monitors, one planner per agent.

    >>> default_instances(["cf1"], launchers=["base"])[-3:]
    [('launcher', 'base'), ('monitor', 'main'), ('planner', 'cf1')]

    Raises:
        ConfigError: an id that is not one key chunk.
    """
    out = list(FIXED_INSTANCES)
    for role, ids in (("launcher", launchers), ("monitor", monitors), ("planner", team)):
        for i in ids:
            try:
                out.append((role, check_id(i.strip(), f"{role} id")))
            except ValueError as e:
                raise ConfigError(str(e)) from None
    return list(dict.fromkeys(out))


# ---------------------------------------------------------------------------------------------------- the ACL
def _key(mission: str, pattern: str) -> str:
    return f"marvel/{mission}/{pattern}"


def write_keys(stream: Stream[Any], role: str, instance: str, mission: str = "*") -> list[str]:
    """The keys of `stream` that `role`/`instance` may write ([] if it is no writer).

    A scoped writer gets its own instance's key: the `agent` part, or the `role`/`instance` parts, are its own;
    other parts are `*`.

    >>> write_keys(Streams.INTENT, "planner", "cf1")
    ['marvel/*/agent/cf1/intent']
    >>> write_keys(Streams.HEARTBEAT, "arbiter", "main")
    ['marvel/*/heartbeat/arbiter/main']
    """
    if role not in stream.writers and "*" not in stream.writers:
        return []
    scoped = role in stream.scoped or "*" in stream.scoped
    own = {"agent": instance, "role": role, "instance": instance} if scoped else {}
    return [_key(mission, stream.pattern.format(**{p: own.get(p, "*") for p in stream.parts}))]


def token_keys(role: str, instance: str, mission: str = "*") -> list[str]:
    """The liveliness tokens an instance may declare: its own, and a bridge's drones'.

    >>> token_keys("bridge", "sim")
    ['marvel/*/alive/bridge/sim/*', 'marvel/*/alive/drone/*/*']
    """
    keys = [_key(mission, f"alive/{role}/{instance}/*")]
    if role == "bridge":
        keys.append(_key(mission, "alive/drone/*/*"))
    return keys


def build_acl(instances: Iterable[Identity], streams: Sequence[Stream[Any]] | None = None,
              mission: str = "*") -> dict[str, Any]:
    """The router's `access_control` config (a plain dict) for these instances, from the stream table.

    Default permission deny. Every identity may subscribe and query everywhere (`READ_MESSAGES`, ingress) and
    the router forwards everything it accepted (every message type, egress); per identity, puts on the keys of
    `write_keys`, queryables and replies on its queryable streams, liveliness tokens on `token_keys`. A `router`
    identity (another router linking to this one) may send everything: it relays others' traffic.

    Args:
        instances: The identities (role, instance).
        streams: The stream table (default `Streams.all()`).
        mission: The mission chunk of every key; `*`: the same rights in every mission on this router.

    >>> acl = build_acl([("planner", "cf1")])
    >>> acl["default_permission"], [r["key_exprs"] for r in acl["rules"] if r["id"] == "put planner/cf1"]
    ('deny', [['marvel/*/agent/cf1/intent', 'marvel/*/agent/cf1/observation', 'marvel/*/heartbeat/planner/cf1']])
    """
    table = list(Streams.all() if streams is None else streams)
    ids = list(dict.fromkeys(instances))
    names = [identity_name(r, i) for r, i in ids]
    rules: list[dict[str, Any]] = [
        {"id": "read", "messages": list(READ_MESSAGES), "flows": ["ingress"], "permission": "allow",
         "key_exprs": ["**"]},
        {"id": "forward", "messages": list(ALL_MESSAGES), "flows": ["egress"], "permission": "allow",
         "key_exprs": ["**"]},
        {"id": "relay", "messages": list(ALL_MESSAGES), "flows": ["ingress"], "permission": "allow",
         "key_exprs": ["**"]},
    ]
    policies: list[dict[str, Any]] = [{"id": "everyone reads", "rules": ["read", "forward"], "subjects": names}]
    routers = [identity_name(r, i) for r, i in ids if r == "router"]
    if routers:
        policies.append({"id": "routers relay", "rules": ["relay"], "subjects": routers})
    else:
        rules.pop()
    for (role, inst), name in zip(ids, names, strict=True):
        if role == "router":
            continue
        puts = [k for s in table if not s.queryable for k in write_keys(s, role, inst, mission)]
        serves = [k for s in table if s.queryable for k in write_keys(s, role, inst, mission)]
        own: list[str] = []
        for what, messages, keys in (("put", ["put"], puts), ("serve", ["declare_queryable", "reply"], serves),
                                     ("token", ["liveliness_token"], token_keys(role, inst, mission))):
            if keys:
                rid = f"{what} {name}"
                rules.append({"id": rid, "messages": messages, "flows": ["ingress"], "permission": "allow",
                              "key_exprs": list(dict.fromkeys(keys))})
                own.append(rid)
        policies.append({"id": name, "rules": own, "subjects": [name]})
    subjects = [{"id": n, "cert_common_names": [n], "usernames": [n]} for n in names]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def _chunks_include(rule: list[str], key: list[str]) -> bool:
    if not rule:
        return not key
    if rule[0] == "**":
        return any(_chunks_include(rule[1:], key[i:]) for i in range(len(key) + 1))
    if not key or key[0] == "**":
        return False
    if rule[0] == "*" or rule[0] == key[0]:
        return _chunks_include(rule[1:], key[1:])
    return False


def key_includes(rule: str, key: str) -> bool:
    """Whether key expression `rule` includes `key` (every key `key` matches also matches `rule`): how zenoh's ACL
    matches a message's key against a rule's (`*` is one chunk, `**` any number; no DSL).

    >>> key_includes("marvel/*/agent/cf1/intent", "marvel/m/agent/cf1/intent")
    True
    >>> key_includes("marvel/*/agent/cf1/intent", "marvel/m/agent/*/intent")
    False
    """
    return _chunks_include(rule.split("/"), key.split("/"))


def acl_allows(acl: dict[str, Any], identity: str, message: str, key: str, flow: str = "ingress") -> bool:
    """What `acl` decides for `identity`'s `message` on `key` (zenoh's priority: deny rule > allow rule >
    default), for unit tests and reviews of a generated ACL.

    >>> acl_allows(build_acl([("planner", "cf1")]), "planner/cf1", "put", "marvel/m/agent/cf2/intent")
    False
    """
    subjects = {s["id"] for s in acl["subjects"]
                if identity in s.get("cert_common_names", [identity]) and identity in s.get("usernames", [identity])}
    rules = {r["id"]: r for r in acl["rules"]}
    verdicts = set()
    for p in acl["policies"]:
        if subjects.isdisjoint(p["subjects"]):
            continue
        for rid in p["rules"]:
            r = rules[rid]
            if (message in r["messages"] and flow in r.get("flows", ["ingress", "egress"])
                    and any(key_includes(k, key) for k in r["key_exprs"])):
                verdicts.add(r["permission"])
    if "deny" in verdicts:
        return False
    return "allow" in verdicts or acl["default_permission"] == "allow"


# ---------------------------------------------------------------------------------------------------- files
def _write_private(path: Path, data: bytes) -> None:
    """Write a secret: mode 0600 from creation on, replaced atomically."""
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, data)
    finally:
        os.close(fd)
    os.replace(tmp, path)


def _write_public(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _cert_pem(cert: x509.Certificate) -> bytes:
    return cert.public_bytes(serialization.Encoding.PEM)


def _now() -> datetime.datetime:
    return datetime.datetime.now(datetime.UTC)


def _make_ca(common_name: str) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])
    now = _now()
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=CA_DAYS))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False, decipher_only=False),
                           critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    return key, cert


def _san(host: str) -> x509.GeneralName:
    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


def _make_leaf(ca_key: ec.EllipticCurvePrivateKey, ca_cert: x509.Certificate, common_name: str,
               hosts: Sequence[str], days: int) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = ec.generate_private_key(ec.SECP256R1())
    now = _now()
    b = (x509.CertificateBuilder()
         .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)]))
         .issuer_name(ca_cert.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
         .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=days))
         .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
         .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                        critical=False)
         .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False))
    if hosts:
        b = b.add_extension(x509.SubjectAlternativeName([_san(h) for h in dict.fromkeys(hosts)]), critical=False)
    return key, b.sign(ca_key, hashes.SHA256())


def router_hosts(hosts: Iterable[str]) -> list[str]:
    """The SANs of a router certificate: the given host names and IPs, plus localhost and 127.0.0.1.

    >>> router_hosts(["10.0.0.1", "base.local", "localhost"])
    ['10.0.0.1', 'base.local', 'localhost', '127.0.0.1']
    """
    return list(dict.fromkeys([h.strip() for h in hosts if h.strip()] + ["localhost", "127.0.0.1"]))


def _manifest_path(root: Path) -> Path:
    return root / "manifest.json"


def read_manifest(directory: str | Path) -> dict[str, Any]:
    """The manifest of a security folder.

    Raises:
        ConfigError: no such folder, or it holds no (readable) manifest.json.
    """
    root = Path(directory)
    if not root.is_dir():
        raise ConfigError(f"security folder {root} does not exist (make it with: marvel security init {root})")
    try:
        data: dict[str, Any] = json.loads(_manifest_path(root).read_text())
    except FileNotFoundError:
        raise ConfigError(f"{root} is not a security folder: no manifest.json "
                          f"(make one with: marvel security init {root})") from None
    except (OSError, ValueError) as e:
        raise ConfigError(f"{_manifest_path(root)} cannot be read: {e}") from None
    return data


def manifest_instances(manifest: dict[str, Any]) -> list[Identity]:
    """The (role, instance) pairs a manifest lists."""
    return [parse_identity(n) for n in manifest.get("instances", [])]


def _load_ca(root: Path) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    try:
        key = serialization.load_pem_private_key((root / "ca.key").read_bytes(), password=None)
        cert = x509.load_pem_x509_certificate((root / "ca.pem").read_bytes())
    except FileNotFoundError as e:
        raise ConfigError(f"{e.filename} is missing: certificates are issued where the CA key is "
                          "(it is not copied to the swarm's hosts)") from None
    except ValueError as e:
        raise ConfigError(f"the CA in {root} cannot be read: {e}") from None
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise ConfigError(f"{root / 'ca.key'} is not an EC private key")
    return key, cert


def _issue(root: Path, ca_key: ec.EllipticCurvePrivateKey, ca_cert: x509.Certificate, ident: Identity,
           hosts: Sequence[str], days: int) -> None:
    role, inst = ident
    name = identity_name(role, inst)
    folder = root / role / inst
    folder.mkdir(parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    key, cert = _make_leaf(ca_key, ca_cert, name, router_hosts(hosts) if role == "router" else (), days)
    _write_private(folder / "key.pem", _key_pem(key))
    _write_public(folder / "cert.pem", _cert_pem(cert))
    cred = {"user": name, "password": secrets.token_urlsafe(24)}
    _write_private(folder / "credential.json", json.dumps(cred).encode())


def _write_router_files(root: Path, instances: Sequence[Identity]) -> None:
    """Every router folder's users.txt (all credentials) and acl.json5 (from the current stream table)."""
    lines = []
    for role, inst in instances:
        cred = _read_credential(root, role, inst)
        lines.append(f"{cred['user']}:{cred['password']}\n")
    acl = json.dumps(build_acl(instances), indent=1).encode()
    for role, inst in instances:
        if role == "router":
            _write_private(root / role / inst / "users.txt", "".join(lines).encode())
            _write_public(root / role / inst / "acl.json5", acl)


def _write_manifest(root: Path, instances: Sequence[Identity], hosts: Sequence[str], days: int) -> None:
    data = {"instances": [identity_name(r, i) for r, i in instances], "router_hosts": router_hosts(hosts),
            "cert_days": days, "updated": _now().isoformat(timespec="seconds")}
    _write_public(_manifest_path(root), json.dumps(data, indent=1).encode())


def make_authority(directory: str | Path, instances: Sequence[Identity], hosts: Sequence[str] = (),
                   days: int = 365, force: bool = False) -> Path:
    """Make a new CA in `directory` and issue every instance's certificate, key and credential, the router's
    dictionary and ACL (`marvel security init`).

    Args:
        directory: The security folder (made if missing).
        instances: The identities to issue (see `default_instances`).
        hosts: Host names / IPs the router is reached at (its certificate's SANs, with localhost, 127.0.0.1).
        days: Validity of the instance certificates [days].
        force: Replace an existing CA (every certificate it signed stops working).

    Raises:
        ConfigError: the folder already has a CA and `force` is not set; a bad id or validity.
    """
    root = Path(directory)
    if (root / "ca.pem").exists() and not force:
        raise ConfigError(f"{root} already has a CA (ca.pem): use `marvel security add {root} ROLE/INSTANCE` to "
                          "issue more, or --force to replace it (every certificate it signed stops working)")
    if days < 1:
        raise ConfigError(f"certificate validity {days} days: use at least 1")
    ids = list(dict.fromkeys(instances))
    if not any(r == "router" for r, _ in ids):
        raise ConfigError("no router instance: the secure profile needs one (router/base)")
    root.mkdir(parents=True, exist_ok=True)
    os.chmod(root, 0o700)
    ca_key, ca_cert = _make_ca(f"marvel-swarm CA {root.resolve().name}")
    _write_private(root / "ca.key", _key_pem(ca_key))
    _write_public(root / "ca.pem", _cert_pem(ca_cert))
    for ident in ids:
        _issue(root, ca_key, ca_cert, ident, hosts, days)
    _write_router_files(root, ids)
    _write_manifest(root, ids, hosts, days)
    return root


def add_instances(directory: str | Path, instances: Sequence[Identity], hosts: Sequence[str] | None = None,
                  days: int | None = None, force: bool = False) -> list[Identity]:
    """Issue more instances with the folder's existing CA and regenerate the routers' dictionary and ACL
    (`marvel security add`); returns the folder's instances afterwards.

    Args:
        directory: A folder made by `make_authority`, with its ca.key.
        instances: The identities to issue.
        hosts: A new router's SANs (default: the manifest's).
        days: Validity [days] (default: the manifest's).
        force: Re-issue an instance that exists (rotation: new key, certificate and password).

    Raises:
        ConfigError: no such folder or CA key; an instance exists and `force` is not set.
    """
    root = Path(directory)
    manifest = read_manifest(root)
    ca_key, ca_cert = _load_ca(root)
    have = manifest_instances(manifest)
    for ident in instances:
        if ident in have and not force:
            raise ConfigError(f"{identity_name(*ident)} already exists in {root}: --force re-issues it "
                              "(new key, certificate and password; restart the router)")
    hosts_ = list(manifest.get("router_hosts", [])) if hosts is None else list(hosts)
    days_ = int(manifest.get("cert_days", 365)) if days is None else days
    for ident in dict.fromkeys(instances):
        _issue(root, ca_key, ca_cert, ident, hosts_, days_)
    all_ids = list(dict.fromkeys([*have, *instances]))
    _write_router_files(root, all_ids)
    _write_manifest(root, all_ids, list(manifest.get("router_hosts", [])) if hosts is None else hosts_, days_)
    return all_ids


def verify_signed_by(directory: str | Path, role: str, instance: str) -> bool:
    """Whether an instance's certificate is signed by the folder's CA (its key checked against ca.pem)."""
    root = Path(directory)
    ca = x509.load_pem_x509_certificate((root / "ca.pem").read_bytes())
    cert = x509.load_pem_x509_certificate((root / role / instance / "cert.pem").read_bytes())
    try:
        cert.verify_directly_issued_by(ca)
    except (InvalidSignature, ValueError, TypeError):
        return False
    return True


# ---------------------------------------------------------------------------------------------------- config
def _read_credential(root: Path, role: str, instance: str) -> dict[str, str]:
    path = root / role / instance / "credential.json"
    try:
        cred = json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"no credential for {role}/{instance} in {root} ({path} is missing): issue one with "
                          f"`marvel security add {root} {role}/{instance}` and copy its folder here") from None
    except (OSError, ValueError) as e:
        raise ConfigError(f"{path} cannot be read: {e}") from None
    if not isinstance(cred, dict) or not {"user", "password"} <= set(cred):
        raise ConfigError(f"{path} is not a credential (needs user and password)")
    return {"user": str(cred["user"]), "password": str(cred["password"])}


def _need(path: Path, what: str, role: str, instance: str, root: Path) -> str:
    if not path.is_file():
        fix = ("copy it from the folder where certificates are issued" if path.name == "ca.pem" else
               f"issue it with `marvel security add {root} {role}/{instance}` and copy its folder here")
        raise ConfigError(f"{what} for {role}/{instance} is missing in {root} ({path}): {fix}")
    return str(path.resolve())


def secure_config_entries(directory: str | Path, role: str, instance: str, router: bool) -> tuple[tuple[str, str],
                                                                                                  ...]:
    """The Zenoh config entries (`key`, json5 value) of one instance in the secure profile.

    Every session: mutual TLS (its key and certificate, the CA as the only root, the server's name verified)
    and its user/password. A router also: its certificate as the listen certificate, mTLS required of every
    client, the dictionary of every credential, and the access-control list of its folder.

    >>> dict(secure_config_entries("lab-sec", "planner", "cf1", router=False))  # doctest: +SKIP
    {'transport/link/tls': '{"root_ca_certificate": ...}', 'transport/auth/usrpwd': '{"user": "planner/cf1", ...}'}

    Raises:
        ConfigError: no security folder, or this instance's certificate, key or credential (or a router's
            dictionary or ACL) is missing.
    """
    root = Path(directory)
    if not root.is_dir():
        raise ConfigError(f"security folder {root} does not exist (make it with: marvel security init {root})")
    check_id(role, "role")
    check_id(instance, "instance id")
    folder = root / role / instance
    ca = _need(root / "ca.pem", "the CA certificate (ca.pem)", role, instance, root)
    cert = _need(folder / "cert.pem", "the certificate", role, instance, root)
    key = _need(folder / "key.pem", "the private key", role, instance, root)
    cred = _read_credential(root, role, instance)
    tls: dict[str, Any] = {"root_ca_certificate": ca, "enable_mtls": True, "connect_private_key": key,
                           "connect_certificate": cert, "verify_name_on_connect": True}
    usrpwd: dict[str, Any] = dict(cred)
    entries = []
    if router:
        tls.update(listen_private_key=key, listen_certificate=cert)
        usrpwd["dictionary_file"] = _need(folder / "users.txt", "the router's user dictionary (users.txt)", role,
                                          instance, root)
        acl_path = _need(folder / "acl.json5", "the router's access-control list (acl.json5)", role, instance, root)
        try:
            acl = json.loads(Path(acl_path).read_text())
        except ValueError as e:
            raise ConfigError(f"{acl_path} cannot be read: {e}") from None
        entries.append(("access_control", json.dumps(acl)))
    return (("transport/link/tls", json.dumps(tls)), ("transport/auth/usrpwd", json.dumps(usrpwd)), *entries)
