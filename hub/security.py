"""Credentials and access control per role for ``revisor up --secure`` (issue 10, item 1).

:func:`write_secrets` writes into ``DIR`` (default ``.revisor/secrets/``, git-ignored; every file 0600, the
directory 0700):

* ``users.txt``: the router's user dictionary (``user:password`` per line): one random password per
  *subject*: ``hub``, ``perception``, ``worker``, ``dashboard`` (the operator), one per vehicle process
  (``vehicles-g0``, ``vehicles-g1``, ...: each may publish only its own vehicles) and one per outside
  planner (``planner-<ID>``);
* ``router.json5``: the router's config: listen endpoints, the dictionary, the access-control policy;
* ``<subject>.json5``: one ready client config per subject that ``zenoh.Config.from_file`` opens (mode,
  endpoint, credentials, scouting off): ``revisor ROLE --config DIR/<subject>.json5``, and for an outside
  planner ``examples/external_planner.py --config DIR/planner-<ID>.json5``; ``vehicles.json5`` is the
  first group's, for symmetry with the roles.

The policy (:func:`acl_policy`) denies by default; each subject is allowed exactly:

=============  ==========================================================  =================================
subject        puts                                                        reads (subscribes, receives)
=============  ==========================================================  =================================
hub            ``scene/obstacles``; the only ``revisor/map`` queryable      perception frames
perception     ``perception/*/boxes|grid|supplementary``                    vehicle states
worker         ``vehicle/*/cmd/revised``, ``status/worker/**``              states, nominals, scene, mode
vehicles-gK    ``vehicle/<own id>/state`` (+ ``cmd/nominal`` if built-in)    own ``cmd/revised``, scene, sim
planner-<ID>   ``vehicle/<ID>/cmd/nominal``                                 states, scene, own revised, status
dashboard      ``control/*`` (mode, sim): the operator's credential          everything
=============  ==========================================================  =================================

plus, for all: the map query, liveliness tokens under ``revisor/alive/<role>/...`` (vehicles also
``alive/vehicle/<own id>``) and liveliness subscriptions. An anonymous client (no credentials) is refused
at ``open()`` by the router's authentication; a wrong password too. Rules name the exact key expressions
the roles declare (a rule on ``revisor/vehicle/v0/state`` does not cover a subscriber on
``revisor/vehicle/*/state``: zenoh matches a declaration only by a rule that includes it).

``--tls`` (with ``--secure``) adds mutual TLS: a CA and one certificate per subject (common name = the
subject) made with ``openssl`` in ``DIR/tls/``, the router listening on ``tls/...``, and the ACL subjects
matching the username *and* the certificate's common name.

Pure: files only (and ``openssl`` for the certificates), no zenoh session (the launcher starts the
router with ``router.json5``).
"""

from __future__ import annotations

import json
import os
import secrets
import subprocess
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from revisor import contract
from revisor.transport import (
    DEFAULT_CONNECT_TIMEOUT_MS,
    DEFAULT_LEASE_MS,
    RX_MAX_FRAME_MESSAGE_BYTES,
    RX_MAX_MESSAGE_BYTES,
    transport_limits,
)

__all__ = ["DEFAULT_SECRETS_DIR", "Subject", "acl_policy", "fleet_subjects", "make_certificates",
           "write_client_config", "write_client_configs", "write_secrets"]

DEFAULT_SECRETS_DIR = ".revisor/secrets"
P = contract.PREFIX


@dataclass(frozen=True)
class Subject:
    """One credential: what it may put, read, declare as liveliness tokens and as queryables."""

    name: str
    puts: tuple[str, ...] = ()
    reads: tuple[str, ...] = ()
    tokens: tuple[str, ...] = ()
    queryables: tuple[str, ...] = ()
    extra: Mapping[str, Any] = field(default_factory=dict)


def fleet_subjects(vehicle_groups: Mapping[str, Iterable[str]], external: Iterable[str] = (),
                   revised_external: bool = True) -> list[Subject]:
    """The subjects of a fleet: the fixed roles, one per vehicle group (``{"g0": [ids]}``), one per
    outside planner. A group's external vehicles publish no nominal (their planner does)."""
    ext = list(external)
    out = [
        Subject("hub", puts=(contract.key_scene(),), reads=(contract.ALL_BOXES, contract.ALL_SUPPLEMENTARY,
                                                           contract.ALL_GRIDS),
                tokens=(f"{P}/alive/hub/**",), queryables=(contract.key_map(),)),
        Subject("perception", puts=(contract.ALL_BOXES, contract.ALL_GRIDS, contract.ALL_SUPPLEMENTARY),
                reads=(contract.ALL_STATES,), tokens=(f"{P}/alive/perception/**",)),
        Subject("worker", puts=(contract.ALL_REVISED, f"{P}/status/worker/**"),
                reads=(contract.ALL_STATES, contract.ALL_NOMINAL, contract.key_scene(),
                       contract.key_worker_mode(), contract.ALL_WORKER_HEARTBEATS),  # the pool's peers
                tokens=(f"{P}/alive/worker/**",)),
        Subject("dashboard", puts=(f"{P}/control/*",), reads=(f"{P}/**",),
                tokens=(f"{P}/alive/dashboard/**",)),
    ]
    for group, ids in vehicle_groups.items():
        ids = list(ids)
        puts = [contract.key_state(v) for v in ids] + [contract.key_nominal(v) for v in ids if v not in ext]
        out.append(Subject(f"vehicles-{group}", puts=tuple(puts),
                           reads=(*(contract.key_revised(v) for v in ids), contract.key_scene(),
                                  contract.key_sim_control()),
                           tokens=(f"{P}/alive/vehicles/**",
                                   *(contract.key_alive("vehicle", v) for v in ids))))
    for vid in ext:
        out.append(Subject(f"planner-{vid}", puts=(contract.key_nominal(vid),),
                           reads=(contract.ALL_STATES, contract.key_state(vid), contract.key_scene(),
                                  contract.key_revised(vid), contract.key_worker_status()),
                           tokens=(f"{P}/alive/planner/{vid}",)))
    return out


def acl_policy(subjects: Iterable[Subject], *, by: Iterable[str] = ("usernames",)) -> dict[str, Any]:
    """The router's ``access_control`` section: deny by default, the subjects' allowances explicitly.

    ``by``: what identifies a subject: ``"usernames"`` (user/password), ``"cert_common_names"`` (mutual
    TLS), or both (a client must then present both: zenoh ANDs the lists of one subject)."""
    rules: list[dict[str, Any]] = [
        # Everyone: ask for the map, hear its reply; liveliness subscriptions and queries.
        {"id": "map-query", "permission": "allow", "flows": ["ingress"], "messages": ["query"],
         "key_exprs": [contract.key_map()]},
        {"id": "map-reply", "permission": "allow", "flows": ["egress"], "messages": ["reply"],
         "key_exprs": [contract.key_map()]},
        {"id": "alive-watch", "permission": "allow", "flows": ["ingress", "egress"],
         "messages": ["declare_liveliness_subscriber", "liveliness_query", "reply"],
         "key_exprs": [f"{P}/alive/**"]},
        # The router tells every client where the subscribers and queryables are (egress declarations):
        # a publisher sends only toward known subscribers, so without this nothing flows at all.
        {"id": "routing", "permission": "allow", "flows": ["egress"],
         "messages": ["declare_subscriber", "declare_queryable"], "key_exprs": [f"{P}/**"]},
        # Tokens reach every watcher (egress); who may *declare* one is each subject's own rule.
        {"id": "alive-tell", "permission": "allow", "flows": ["egress"], "messages": ["liveliness_token"],
         "key_exprs": [f"{P}/alive/**"]},
    ]
    policies: list[dict[str, Any]] = []
    subject_list: list[dict[str, Any]] = []
    subjects = list(subjects)
    for s in subjects:
        own = []
        if s.reads:
            rules.append({"id": f"{s.name}-subscribe", "permission": "allow", "flows": ["ingress"],
                          "messages": ["declare_subscriber"], "key_exprs": list(s.reads)})
            rules.append({"id": f"{s.name}-receive", "permission": "allow", "flows": ["egress"],
                          "messages": ["put"], "key_exprs": list(s.reads)})
            own += [f"{s.name}-subscribe", f"{s.name}-receive"]
        if s.puts:
            rules.append({"id": f"{s.name}-put", "permission": "allow", "flows": ["ingress"],
                          "messages": ["put"], "key_exprs": list(s.puts)})
            own.append(f"{s.name}-put")
        if s.tokens:
            rules.append({"id": f"{s.name}-token", "permission": "allow", "flows": ["ingress"],
                          "messages": ["liveliness_token"], "key_exprs": list(s.tokens)})
            own.append(f"{s.name}-token")
        if s.queryables:
            rules.append({"id": f"{s.name}-queryable", "permission": "allow", "flows": ["ingress"],
                          "messages": ["declare_queryable"], "key_exprs": list(s.queryables)})
            rules.append({"id": f"{s.name}-answer", "permission": "allow", "flows": ["ingress"],
                          "messages": ["reply"], "key_exprs": list(s.queryables)})
            own += [f"{s.name}-queryable", f"{s.name}-answer"]
        subject_list.append({"id": s.name, **{kind: [s.name] for kind in by}})
        policies.append({"id": f"{s.name}-policy", "rules": own, "subjects": [s.name]})
    everyone = [s.name for s in subjects]
    policies.append({"id": "everyone", "subjects": everyone,
                     "rules": ["map-query", "map-reply", "routing", "alive-watch", "alive-tell"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subject_list,
            "policies": policies}


def _write_private(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` readable by its owner only (0600), created so from the start."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(path, 0o600)  # an existing file keeps its old mode through O_CREAT


def _transport(max_message_bytes: int) -> dict[str, Any]:
    """The lease, and zenoh's receive cap and shared memory off (see revisor.transport's RX_MAX_*)."""
    out = transport_limits(max_message_bytes)
    out["link"]["tx"] = {"lease": DEFAULT_LEASE_MS}
    return out


def _client_config(endpoints: list[str], user: str | None, password: str | None,
                   tls: Mapping[str, str] | None = None,
                   max_message_bytes: int = RX_MAX_MESSAGE_BYTES) -> dict[str, Any]:
    cfg: dict[str, Any] = {
        "mode": "client",
        "connect": {"endpoints": endpoints, "timeout_ms": DEFAULT_CONNECT_TIMEOUT_MS,
                    "exit_on_failure": True},
        "listen": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": _transport(max_message_bytes),
    }
    if user is not None:
        cfg["transport"]["auth"] = {"usrpwd": {"user": user, "password": password}}
    if tls:
        cfg["transport"]["link"]["tls"] = dict(tls)
    return cfg


def write_client_config(path: Path, endpoints: list[str], user: str | None, password: str | None,
                        tls: Mapping[str, str] | None = None,
                        max_message_bytes: int = RX_MAX_MESSAGE_BYTES) -> Path:
    """One client config file (JSON, which is JSON5) for ``zenoh.Config.from_file``; mode 0600."""
    _write_private(path, json.dumps(_client_config(endpoints, user, password, tls, max_message_bytes),
                                    indent=1) + "\n")
    return path


def router_config_dict(listen: list[str], users_file: Path | None, acl: Mapping[str, Any],
                       tls: Mapping[str, str] | None = None) -> dict[str, Any]:
    cfg: dict[str, Any] = {
        "mode": "router", "listen": {"endpoints": listen}, "connect": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "adminspace": {"enabled": True}, "timestamping": {"enabled": True},
        "transport": _transport(RX_MAX_FRAME_MESSAGE_BYTES),  # it reassembles all it forwards, grids too
        "access_control": dict(acl),
    }
    if users_file is not None:
        cfg["transport"]["auth"] = {"usrpwd": {"dictionary_file": str(users_file)}}
    if tls:
        cfg["transport"]["link"]["tls"] = dict(tls)
    return cfg


def _openssl(*args: str) -> None:
    subprocess.run(["openssl", *args], check=True, capture_output=True, timeout=60)


def make_certificates(directory: Path, names: Iterable[str], hosts: Iterable[str] = ()) -> dict[str, Any]:
    """A fresh CA and one key + certificate per name (common name = the name), with ``openssl``.

    The router's certificate (``router``) carries ``localhost``, ``127.0.0.1`` and ``hosts`` as subject
    alternative names (the clients check the name they connect to). P-256 keys, valid 365 days."""
    tls = directory / "tls"
    tls.mkdir(exist_ok=True)
    os.chmod(tls, 0o700)
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    _openssl("req", "-x509", *ec, "-keyout", str(tls / "ca.key"), "-out", str(tls / "ca.pem"), "-days", "365",
             "-subj", "/CN=revisor-ca")
    sans = ["DNS:localhost", "IP:127.0.0.1", *(f"IP:{h}" if h.replace(".", "").isdigit() else f"DNS:{h}"
                                                for h in hosts)]
    out: dict[str, Any] = {"ca": tls / "ca.pem"}
    for name in ["router", *names]:
        ext = tls / f"{name}.ext"
        ext.write_text(f"subjectAltName={','.join(sans if name == 'router' else ['DNS:' + name])}\n"
                       "basicConstraints=CA:FALSE\nkeyUsage=digitalSignature\n"
                       "extendedKeyUsage=serverAuth,clientAuth\n")
        _openssl("req", *ec, "-keyout", str(tls / f"{name}.key"), "-out", str(tls / f"{name}.csr"),
                 "-subj", f"/CN={name}")
        _openssl("x509", "-req", "-in", str(tls / f"{name}.csr"), "-CA", str(tls / "ca.pem"), "-CAkey",
                 str(tls / "ca.key"), "-CAcreateserial", "-out", str(tls / f"{name}.pem"), "-days", "365",
                 "-extfile", str(ext))
        out[name] = (tls / f"{name}.key", tls / f"{name}.pem")
    for f in tls.iterdir():
        os.chmod(f, 0o600)
    return out


def write_secrets(directory: str | Path, listen: list[str], subjects: Iterable[Subject], *,
                  tls_hosts: Iterable[str] | None = None) -> dict[str, Any]:
    """Fresh passwords, the users file, the ACL and the router's config in ``directory``; with
    ``tls_hosts`` (a list, maybe empty) also a CA and a certificate per subject for mutual TLS, the ACL
    then matching both the username and the certificate's common name.

    Returns ``{"dir", "router_config", "users": {subject: password}, "tls": ... or None}``; the client
    configs are written by :func:`write_client_configs` once the router's real endpoint is known."""
    d = Path(directory).resolve()
    d.mkdir(parents=True, exist_ok=True)
    os.chmod(d, 0o700)
    subjects = list(subjects)
    users = {s.name: secrets.token_urlsafe(24) for s in subjects}
    users_file = d / "users.txt"
    _write_private(users_file, "".join(f"{u}:{p}\n" for u, p in users.items()))
    router = d / "router.json5"
    certs = None if tls_hosts is None else make_certificates(d, users, tls_hosts)
    tls = None if certs is None else {"root_ca_certificate": str(certs["ca"]),
                                      "listen_private_key": str(certs["router"][0]),
                                      "listen_certificate": str(certs["router"][1]), "enable_mtls": True}
    by = ("usernames",) if certs is None else ("usernames", "cert_common_names")
    text = json.dumps(router_config_dict(listen, users_file, acl_policy(subjects, by=by), tls), indent=1)
    _write_private(router, text + "\n")
    gitignore = d / ".gitignore"
    if not gitignore.exists():
        _write_private(gitignore, "*\n")
    return {"dir": d, "router_config": router, "users": users, "tls": certs}


def write_client_configs(directory: str | Path, endpoints: list[str], users: Mapping[str, str],
                         certs: Mapping[str, Any] | None = None) -> dict[str, Path]:
    """``<subject>.json5`` for every subject (and ``vehicles.json5`` = the first vehicle group's)."""
    d = Path(directory).resolve()

    def tls(u: str) -> dict[str, Any] | None:
        if certs is None:
            return None
        key, cert = certs[u]
        return {"root_ca_certificate": str(certs["ca"]), "connect_private_key": str(key),
                "connect_certificate": str(cert), "enable_mtls": True}

    # The operator's dashboard (and a recorder using its file) shows the camera grids: the frame-sized cap.
    out = {u: write_client_config(d / f"{u}.json5", endpoints, u, p, tls(u),
                                  RX_MAX_FRAME_MESSAGE_BYTES if u in ("dashboard", "hub") else
                                  RX_MAX_MESSAGE_BYTES)
           for u, p in users.items()}
    groups = sorted(u for u in users if u.startswith("vehicles-"))
    if groups:
        out["vehicles"] = write_client_config(d / "vehicles.json5", endpoints, groups[0], users[groups[0]],
                                              tls(groups[0]))
    return out
