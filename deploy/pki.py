"""A private certificate authority for a secure multi-machine run: mutual TLS between the learner and its
actors, and their relays (`usfnav secure init`, `usfnav secure add-actor` and `usfnav secure add-relay`), and
the list of the certificates it revoked (`usfnav secure revoke`).

The layout, so that each machine gets only its own folder:

    DIR/ca.pem, DIR/ca-key.pem            the CA (its key never leaves DIR; only add-actor and add-relay need it)
    DIR/learner/{ca.pem,cert.pem,key.pem,zenoh.json5}
    DIR/actors/NAME/{ca.pem,cert.pem,key.pem,zenoh.json5}
    DIR/relays/NAME/{ca.pem,cert.pem,key.pem,zenoh.json5}   usfnav secure add-relay: one per actor host
    DIR/learner/revoked.crl.pem           usfnav secure revoke: an X.509 CRL the CA signed, read by the learner

An issued certificate is kept only in its identity folder: `revoke` reads its serial number there.

Keys are ECDSA P-256 in PKCS#8, written 0600 and never printed. A certificate's common name is the
learner's, the actor's or the relay's name: Zenoh's access control knows a TLS client by it. The learner's
certificate names every learner host (IP or DNS), and a relay's every address its actors dial, so actors and
relays keep Zenoh's name verification on. The json5 files hold file names relative to their folder;
`common/wire/session.py` resolves them there, so a folder can be copied to its machine on its own. The keys
are made with `cryptography`, not by hand.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from common.run_folder import atomic_write
from common.wire.identity import REVOCATION_LIST, load_revocation_list
from common.wire.keys import Keys, check_name

CA_NAME = "usfnav-ca"
LEARNER_NAME = "learner"
DEFAULT_DAYS = 365
KEY_FILE, CERT_FILE, CA_FILE = "key.pem", "cert.pem", "ca.pem"


def _private(path: Path, data: bytes) -> None:
    """Written 0600 from the first byte: a key must never be readable by others, even for a moment."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, 0o600)


def _public(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)


def _key_bytes(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def _pem(certificate: x509.Certificate) -> bytes:
    return certificate.public_bytes(serialization.Encoding.PEM)


def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _alternative_name(host: str) -> x509.GeneralName:
    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


def _issue(
    common_name: str,
    ca_key: ec.EllipticCurvePrivateKey,
    ca_certificate: x509.Certificate,
    days: int,
    hosts: list[str] = (),
) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.UTC)
    usages = [ExtendedKeyUsageOID.CLIENT_AUTH] + ([ExtendedKeyUsageOID.SERVER_AUTH] if hosts else [])
    builder = (
        x509.CertificateBuilder()
        .subject_name(_name(common_name))
        .issuer_name(ca_certificate.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))  # clocks of different machines differ a little
        .not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(True, False, True, False, False, False, False, False, False), critical=True
        )  # digital signature, key encipherment
        .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
    )
    if hosts:
        builder = builder.add_extension(x509.SubjectAlternativeName([_alternative_name(h) for h in hosts]), False)
    return key, builder.sign(ca_key, hashes.SHA256())


ANY_RUN = Keys.every_run()
UPDATES = [ANY_RUN.gradients_all, ANY_RUN.rollouts_all, ANY_RUN.stats_all]
QUERIES = [ANY_RUN.hello, ANY_RUN.weights_query, ANY_RUN.status]
BROADCASTS = [ANY_RUN.weights, ANY_RUN.control]
# What an actor may do, seen from the learner (the router): everything else is denied. The two egress
# declarations are easy to miss: without the learner's subscriber declarations going out, an actor's declared
# publisher never sends, and without the liveliness subscriber coming in, it never sees the learner leave.
ACTOR_RULES = [
    ("actor-updates-in", "ingress", "put", UPDATES),
    ("actor-queries-in", "ingress", "query", QUERIES),
    ("learner-replies-out", "egress", "reply", QUERIES),
    ("actor-subscribes-in", "ingress", "declare_subscriber", BROADCASTS),
    ("learner-broadcasts-out", "egress", "put", BROADCASTS),
    ("actor-token-in", "ingress", "liveliness_token", [ANY_RUN.actors_alive]),
    ("actor-finds-learner-in", "ingress", "liveliness_query", [ANY_RUN.learner_alive]),
    ("actor-watches-learner-in", "ingress", "declare_liveliness_subscriber", [ANY_RUN.learner_alive]),
    ("learner-token-out", "egress", "liveliness_token", [ANY_RUN.learner_alive]),
    ("learner-subscribers-out", "egress", "declare_subscriber", UPDATES),
    # a relay (usfnav relay) is a router: it routes its actors' queries to the queryables it has heard of, so
    # it must hear of the learner's. A client sends every query to its router anyway, so to an actor this
    # declaration tells nothing it could use
    ("learner-queryables-out", "egress", "declare_queryable", QUERIES),
]
# What the learner may do, seen from a relay: everything in usfnav's key space. It is the link whose certificate
# is the learner's (CN LEARNER_NAME, which no actor or relay may take), checked against the CA by mutual TLS.
LEARNER_MESSAGES = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
]


# deploy/zenoh/multi-host.json5's settings (tests/test_deploy_files.py keeps the two equal): a secure run spans
# machines, where shared memory carries nothing (off, so that a run on one machine sends its bytes through TLS
# too), a learner pausing for a checkpoint must keep its actors (the lease), and tens of MB of gradient must fit
MULTI_HOST_TRANSPORT = {
    "shared_memory": {"enabled": False},
    "link": {
        "tx": {
            "lease": 20000,
            "keep_alive": 4,
            # as deploy/zenoh/multi-host.json5: a weights broadcast must not be dropped for taking 100 ms at 1 Gbit/s,
            # and an actor blocked on a learner that reads nothing for a while keeps its link for the lease
            "queue": {
                "congestion_control": {
                    "drop": {"max_wait_before_drop_fragments": 1_000_000},
                    "block": {"wait_before_close": 20_000_000},
                }
            },
        },
        "rx": {"max_message_size": 268435456},
    },
}


def _transport(tls: dict) -> dict:
    link = {**MULTI_HOST_TRANSPORT["link"], "protocols": ["tls"], "tls": {**tls, "enable_mtls": True}}
    return {**MULTI_HOST_TRANSPORT, "link": link}


def learner_zenoh_config() -> dict:
    """The learner's Zenoh settings: TLS only, only clients whose certificate the CA signed, and for them
    only what an actor does (default deny): an actor cannot publish weights or control."""
    tls = {"root_ca_certificate": CA_FILE, "listen_certificate": CERT_FILE, "listen_private_key": KEY_FILE}
    rules = _actor_rules()
    access_control = {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        # every TLS link has passed mutual TLS, so it holds a certificate this CA signed: an actor added
        # later needs no new rule, and so no learner restart (Zenoh cannot reload its ACL)
        "subjects": [{"id": "ca-signed", "link_protocols": ["tls"]}],
        "policies": [{"id": "actors", "rules": [r["id"] for r in rules], "subjects": ["ca-signed"]}],
    }
    return {"transport": _transport(tls), "access_control": access_control}


def _actor_rules() -> list[dict]:
    return [
        {"id": rule, "permission": "allow", "flows": [flow], "messages": [message], "key_exprs": keys}
        for rule, flow, message, keys in ACTOR_RULES
    ]


def relay_zenoh_config() -> dict:
    """A relay's Zenoh settings: TLS only, with its one certificate both for its actors (it listens) and to
    the learner (it connects). Toward its actors, the learner's own access control: behind a relay an actor may
    do exactly what it may at the learner, so it cannot overhear another actor's updates there, answer hellos,
    or broadcast weights and control. Toward the learner, anything in usfnav's key space."""
    tls = {
        "root_ca_certificate": CA_FILE,
        "listen_certificate": CERT_FILE,
        "listen_private_key": KEY_FILE,
        "connect_certificate": CERT_FILE,
        "connect_private_key": KEY_FILE,
    }
    rules = _actor_rules()
    learner_rule = {
        "id": "learner-all",
        "permission": "allow",
        "flows": ["ingress", "egress"],
        "messages": LEARNER_MESSAGES,
        "key_exprs": ["usfnav/**"],
    }
    access_control = {
        "enabled": True,
        "default_permission": "deny",
        "rules": [*rules, learner_rule],
        # the learner's link matches both subjects, and gets both policies' rules
        "subjects": [
            {"id": "ca-signed", "link_protocols": ["tls"]},
            {"id": "learner", "cert_common_names": [LEARNER_NAME]},
        ],
        "policies": [
            {"id": "actors", "rules": [r["id"] for r in rules], "subjects": ["ca-signed"]},
            {"id": "learner", "rules": ["learner-all"], "subjects": ["learner"]},
        ],
    }
    return {"transport": _transport(tls), "access_control": access_control}


def actor_zenoh_config() -> dict:
    tls = {"root_ca_certificate": CA_FILE, "connect_certificate": CERT_FILE, "connect_private_key": KEY_FILE}
    return {"transport": _transport(tls)}


def _write_identity(folder: Path, key, certificate, ca_pem: bytes, zenoh: dict) -> None:
    _private(folder / KEY_FILE, _key_bytes(key))
    _public(folder / CERT_FILE, _pem(certificate))
    _public(folder / CA_FILE, ca_pem)
    _public(folder / "zenoh.json5", (json.dumps(zenoh, indent=2) + "\n").encode())


def _certificate_name(name: str, kind: str = "actor") -> str:
    """A name without a dot: a certificate for NAME also proves NAME.SUFFIX, the names of replicas that
    share it (`common/wire/identity.py`), so a dotted certificate name could claim another's replicas. Not the
    learner's: a relay trusts that name with everything (relay_zenoh_config)."""
    check_name(kind, name)
    if "." in name:
        raise ValueError(f"{kind} certificate name {name}: no dots (a certificate for NAME also proves NAME.SUFFIX)")
    if name == LEARNER_NAME:
        raise ValueError(f"{kind} certificate name {name}: that is the learner's")
    return name


def _new_identity_folder(directory: Path, kind: str, name: str) -> Path:
    """DIR/actors/NAME or DIR/relays/NAME, refused when either exists: a relay's certificate would also prove
    the actor name NAME in a hello, so actors and relays share one set of names."""
    for taken in (directory / "actors" / name, directory / "relays" / name):
        if taken.exists():
            raise ValueError(f"{taken} exists already: a name is one identity, an actor's or a relay's")
    return directory / f"{kind}s" / name


def _load_ca(directory: Path) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    try:
        key = serialization.load_pem_private_key((directory / "ca-key.pem").read_bytes(), password=None)
        certificate = x509.load_pem_x509_certificate((directory / CA_FILE).read_bytes())
    except FileNotFoundError:
        raise ValueError(
            f"{directory} holds no usfnav CA (ca.pem and ca-key.pem): create one with usfnav secure init"
        ) from None
    except ValueError:
        raise ValueError(f"{directory}: ca.pem or ca-key.pem is damaged") from None
    return key, certificate


def init_pki(
    directory: str | Path, learner_hosts: list[str], actors: list[str], days: int = DEFAULT_DAYS
) -> list[Path]:
    """A new CA in `directory`, the learner's identity for `learner_hosts`, and one identity per actor.
    Returns the folders written. Refuses a directory that already holds a CA."""
    directory = Path(directory)
    if not learner_hosts or not all(learner_hosts):
        raise ValueError("--learner-host: name at least one host (IP or DNS) that actors will connect to")
    if days < 1:
        raise ValueError(f"--days: at least 1, got {days}")
    names = [_certificate_name(a) for a in actors]
    if len(set(names)) != len(names):
        raise ValueError("--actors: each name once")
    if (directory / "ca-key.pem").exists():
        raise ValueError(f"{directory} already holds a CA; add actors with usfnav secure add-actor")
    ca_key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.UTC)
    ca_certificate = (
        x509.CertificateBuilder()
        .subject_name(_name(CA_NAME))
        .issuer_name(_name(CA_NAME))
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(False, False, False, False, False, True, True, False, False), critical=True)
        .sign(ca_key, hashes.SHA256())
    )
    _private(directory / "ca-key.pem", _key_bytes(ca_key))
    _public(directory / CA_FILE, _pem(ca_certificate))
    key, certificate = _issue(LEARNER_NAME, ca_key, ca_certificate, days, list(learner_hosts))
    _write_identity(directory / "learner", key, certificate, _pem(ca_certificate), learner_zenoh_config())
    return [directory / "learner", *(add_actor(directory, name, days) for name in names)]


def add_actor(directory: str | Path, name: str, days: int = DEFAULT_DAYS) -> Path:
    """A CA-signed identity for one more actor, in DIR/actors/NAME: it can join a running secure learner."""
    directory = Path(directory)
    folder = _new_identity_folder(directory, "actor", _certificate_name(name))
    ca_key, ca_certificate = _load_ca(directory)
    key, certificate = _issue(name, ca_key, ca_certificate, days)
    _write_identity(folder, key, certificate, _pem(ca_certificate), actor_zenoh_config())
    return folder


def add_relay(directory: str | Path, name: str, hosts: list[str], days: int = DEFAULT_DAYS) -> Path:
    """A CA-signed identity for a relay, in DIR/relays/NAME, for every address in `hosts` its actors dial. It
    joins a running secure learner: the learner admits every CA-signed link, and a relay is one."""
    directory = Path(directory)
    if not hosts or not all(hosts):
        raise ValueError("--host: name at least one host (IP or DNS) that the relay's actors will connect to")
    if days < 1:
        raise ValueError(f"--days: at least 1, got {days}")
    folder = _new_identity_folder(directory, "relay", _certificate_name(name, "relay"))
    ca_key, ca_certificate = _load_ca(directory)
    key, certificate = _issue(name, ca_key, ca_certificate, days, list(hosts))
    _write_identity(folder, key, certificate, _pem(ca_certificate), relay_zenoh_config())
    return folder


def revoke(directory: str | Path, name: str) -> tuple[Path, bool]:
    """Revoke the certificate in DIR/actors/NAME or DIR/relays/NAME: its serial number joins the CA's
    revocation list, DIR/learner/revoked.crl.pem, which a learner given DIR/learner reads while it runs.
    Returns the list and whether the certificate is newly revoked (a second revoke changes nothing)."""
    directory = Path(directory)
    ca_key, ca_certificate = _load_ca(directory)
    _certificate_name(name, "actor or relay")
    found = [
        f / CERT_FILE for f in (directory / "actors" / name, directory / "relays" / name) if (f / CERT_FILE).exists()
    ]
    if not found:
        raise ValueError(f"{directory} holds no actor or relay named {name} (no actors/{name} or relays/{name})")
    try:
        serial = x509.load_pem_x509_certificate(found[0].read_bytes()).serial_number
    except ValueError:
        raise ValueError(f"{found[0]}: not a readable certificate") from None
    path = directory / "learner" / REVOCATION_LIST
    listed = load_revocation_list(path, ca_certificate)
    entries = list(listed) if listed is not None else []
    if serial in {entry.serial_number for entry in entries}:
        return path, False
    now = datetime.datetime.now(datetime.UTC)
    builder = (
        x509.CertificateRevocationListBuilder()
        .issuer_name(ca_certificate.subject)
        .last_update(now)
        # the CA's own end: the learner reads the list whenever it changes, so it never needs to expire sooner
        .next_update(max(ca_certificate.not_valid_after_utc, now + datetime.timedelta(days=1)))
    )
    for entry in entries:
        builder = builder.add_revoked_certificate(entry)
    builder = builder.add_revoked_certificate(
        x509.RevokedCertificateBuilder().serial_number(serial).revocation_date(now).build()
    )
    crl = builder.sign(ca_key, hashes.SHA256())
    atomic_write(path, lambda partial: partial.write_bytes(crl.public_bytes(serialization.Encoding.PEM)))
    return path, True
