"""An actor's proof, in its hello, that it holds the certificate of the name it registers under (the secure
profile, deploy/pki.py). Zenoh's access control cannot tie a key such as `gradients/<actor>` to the caller's
certificate, and a received sample carries no authenticated sender. So the learner checks this proof once, at
the hello. Its welcome, which only the querier receives, then carries a secret token, and every update and
stats message must carry that token (docs/protocol.md).

The hello takes two rounds. The actor first asks for a nonce (a hello whose proof is an empty map), then signs
the run, its name and that nonce. The learner accepts each nonce once and for NONCE_SECONDS, so a proof that
was captured (a log, a core dump, a relay that saw it in the clear) cannot register anyone again.

The learner also refuses a certificate that the CA's revocation list names (`usfnav secure revoke`), at the
hello and, through the fleet, in every update and stats of a registration made with it. It reads the list
next to the CA's certificate (REVOCATION_LIST), at its start and again whenever the file changes.
"""

from __future__ import annotations

import datetime
import hashlib
import hmac
import os
import secrets
import struct
import threading
import time
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

from common.logs import shown

REVOCATION_LIST = "revoked.crl.pem"  # next to the CA certificate the learner is given (DIR/learner/ca.pem)
NONCE_SECONDS = 60.0  # between the nonce and the hello that signs it: seconds at most, a slow link included
MAX_SPENT_NONCES = 100_000  # hellos in NONCE_SECONDS; beyond that a hello waits (a flood, never a fleet)
_ISSUED = struct.Struct(">Q")  # when a nonce was issued, in ms of the learner's monotonic clock
_RANDOM_BYTES, _MAC_BYTES = 16, 16
NONCE_BYTES = _ISSUED.size + _RANDOM_BYTES + _MAC_BYTES


class IdentityError(ValueError):
    """A hello whose proof of identity fails; the reason is safe to log and to send back."""


def _signed_bytes(run: str, actor: str, nonce: bytes) -> bytes:
    return f"usfnav hello\0{run}\0{actor}\0{nonce.hex()}".encode()


def is_nonce_request(proof: object) -> bool:
    """A hello whose proof is an empty map asks for the nonce its second hello must sign."""
    return proof == {}


def prove(folder: str | Path, run: str, actor: str, nonce: bytes) -> dict[str, bytes]:
    """The proof an actor with the identity in `folder` (cert.pem, key.pem) sends in its hello, signing the
    nonce the learner gave it."""
    folder = Path(folder)
    key = serialization.load_pem_private_key((folder / "key.pem").read_bytes(), password=None)
    signature = key.sign(_signed_bytes(run, actor, nonce), ec.ECDSA(hashes.SHA256()))
    return {"certificate": (folder / "cert.pem").read_bytes(), "signature": signature, "nonce": nonce}


class Nonces:
    """The learner's nonces. Issuing one keeps no state: it carries when it was issued and a MAC under a
    secret of this learner process, so a flood of requests costs no memory, and a nonce of another learner
    (or an earlier start of this one) is unknown here. Only spent nonces are kept, for NONCE_SECONDS, and a
    nonce is spent only by a hello whose signature is valid."""

    def __init__(self) -> None:
        self._secret = secrets.token_bytes(32)
        self._spent: dict[bytes, float] = {}  # nonce -> when it stops being valid anyway
        self._lock = threading.Lock()

    def issue(self) -> bytes:
        body = _ISSUED.pack(int(time.monotonic() * 1000)) + secrets.token_bytes(_RANDOM_BYTES)
        return body + self._mac(body)

    def _mac(self, body: bytes) -> bytes:
        return hmac.new(self._secret, body, hashlib.sha256).digest()[:_MAC_BYTES]

    def check(self, nonce: object) -> float:
        """When `nonce` stops being valid (monotonic seconds), once it is one this learner issued, still valid
        and not spent."""
        if not isinstance(nonce, bytes) or len(nonce) != NONCE_BYTES:
            raise IdentityError(f"proof: the nonce is {NONCE_BYTES} bytes from the learner (ask for one first)")
        body, mac = nonce[:-_MAC_BYTES], nonce[-_MAC_BYTES:]
        if not hmac.compare_digest(mac, self._mac(body)):
            raise IdentityError("proof: a nonce this learner never issued (another learner's, or made up)")
        expires = _ISSUED.unpack_from(body)[0] / 1000 + NONCE_SECONDS
        if time.monotonic() > expires:
            raise IdentityError(f"proof: the nonce is older than {NONCE_SECONDS:g} s: ask for a new one")
        with self._lock:
            if nonce in self._spent:
                raise IdentityError("proof: the nonce was used already (a replayed hello): ask for a new one")
        return expires

    def spend(self, nonce: bytes, expires: float) -> None:
        """Mark a checked nonce used; an IdentityError if another hello spent it in between."""
        now = time.monotonic()
        with self._lock:
            if nonce in self._spent:
                raise IdentityError("proof: the nonce was used already (a replayed hello): ask for a new one")
            if len(self._spent) >= MAX_SPENT_NONCES:
                self._spent = {n: t for n, t in self._spent.items() if t >= now}
                if len(self._spent) >= MAX_SPENT_NONCES:
                    raise IdentityError(f"more than {MAX_SPENT_NONCES:,} hellos in {NONCE_SECONDS:g} s: try later")
            self._spent[nonce] = expires


def verify(
    proof: object, ca: x509.Certificate, run: str, actor: str, nonces: Nonces, revoked: frozenset[int] = frozenset()
) -> int:
    """The serial number of the certificate that `proof` shows its sender holds: one that `ca` signed for
    `actor`, not revoked, and whose key signed a nonce from `nonces` that no hello used before."""
    if not isinstance(proof, dict) or set(proof) != {"certificate", "signature", "nonce"}:
        if isinstance(proof, dict) and set(proof) == {"certificate", "signature"}:
            raise IdentityError("proof: no nonce; this learner wants a hello in two rounds (an older actor?)")
        raise IdentityError("this learner admits only actors that prove their name with their certificate (--secure)")
    certificate, signature = proof["certificate"], proof["signature"]
    if not isinstance(certificate, bytes) or not isinstance(signature, bytes) or len(certificate) > 16_384:
        raise IdentityError("proof: a certificate (PEM) and a signature, as bytes")
    try:
        cert = x509.load_pem_x509_certificate(certificate)
        cert.verify_directly_issued_by(ca)
    except (ValueError, TypeError, InvalidSignature):
        raise IdentityError("proof: the certificate is not one this learner's CA signed") from None
    now = datetime.datetime.now(datetime.UTC)
    if not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
        raise IdentityError(f"proof: the certificate is not valid now (until {cert.not_valid_after_utc:%Y-%m-%d})")
    names = [a.value for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)]
    if len(names) != 1 or not proves(names[0], actor):
        raise IdentityError(f"proof: the certificate names {shown(names)}, not {actor}")
    if cert.serial_number in revoked:
        raise IdentityError(f"proof: the certificate of {names[0]} is revoked (usfnav secure revoke)")
    public_key = cert.public_key()
    if not isinstance(public_key, ec.EllipticCurvePublicKey):
        raise IdentityError("proof: an ECDSA certificate is expected (usfnav secure init)")
    nonce = proof["nonce"]
    expires = nonces.check(nonce)
    try:
        public_key.verify(signature, _signed_bytes(run, actor, nonce), ec.ECDSA(hashes.SHA256()))
    except InvalidSignature:
        raise IdentityError("proof: the signature does not match the certificate and nonce") from None
    nonces.spend(nonce, expires)
    return cert.serial_number


def proves(common_name: str, actor: str) -> bool:
    """A certificate for NAME proves the actor names NAME and NAME.SUFFIX: the second for replicas that share
    one certificate (compose's `deploy.replicas`, `usfnav actor --replica`). Certificate names hold no dot
    (deploy/pki.py), so no certificate's names overlap another's."""
    return "." not in common_name and (actor == common_name or actor.startswith(common_name + "."))


def certificate_name(folder: str | Path) -> str:
    """The common name of the certificate in an identity folder: the actor name it proves."""
    path = Path(folder) / "cert.pem"
    try:
        cert = x509.load_pem_x509_certificate(path.read_bytes())
    except (OSError, ValueError):
        raise ValueError(f"--secure: {path} is not a readable PEM certificate (usfnav secure init)") from None
    names = [a.value for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)]
    if len(names) != 1:
        raise ValueError(f"--secure: {path} names {shown(names)}; an actor certificate names one actor")
    return names[0]


def load_ca(path: str | Path) -> x509.Certificate:
    try:
        return x509.load_pem_x509_certificate(Path(path).read_bytes())
    except (OSError, ValueError):
        raise ValueError(f"{path}: not a readable CA certificate (PEM)") from None


def load_revocation_list(path: str | Path, ca: x509.Certificate) -> x509.CertificateRevocationList | None:
    """The CA's revocation list at `path`; None where there is none (nothing is revoked). A ValueError in
    one line for a file that is not a CRL, or not one this CA signed."""
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise ValueError(f"{path}: the revocation list cannot be read ({exc.strerror})") from None
    try:
        crl = x509.load_pem_x509_crl(data)
    except ValueError:
        raise ValueError(f"{path}: not a revocation list (PEM CRL; usfnav secure revoke writes it)") from None
    if crl.issuer != ca.subject or not crl.is_signature_valid(ca.public_key()):
        raise ValueError(f"{path}: a revocation list that this CA did not sign") from None
    return crl


class RevocationList:
    """The serial numbers that the CA's revocation list next to `ca_path` revokes, read at the start (an
    error there is the learner's) and again by `refresh` whenever the file changes."""

    def __init__(self, ca: x509.Certificate, ca_path: str | Path):
        self.ca, self.path = ca, Path(ca_path).with_name(REVOCATION_LIST)
        self._lock = threading.Lock()  # hellos (Zenoh's threads) and the learner's bookkeeper both refresh
        self._seen = self._signature()
        self.serials = self._read()

    def _signature(self) -> tuple[int, int, int] | None:
        """What changes whenever the file does: `usfnav secure revoke` replaces it (a new inode)."""
        try:
            stat = os.stat(self.path)
        except FileNotFoundError:
            return None
        return stat.st_ino, stat.st_mtime_ns, stat.st_size

    def _read(self) -> frozenset[int]:
        crl = load_revocation_list(self.path, self.ca)
        return frozenset(entry.serial_number for entry in crl) if crl is not None else frozenset()

    def refresh(self) -> bool:
        """Read the list again if its file changed; whether it did. A list that cannot be read now keeps the
        serials read before (a ValueError says why, once per change): a damaged copy must not let a revoked
        certificate back in."""
        with self._lock:
            signature = self._signature()
            if signature == self._seen:
                return False
            self._seen = signature
            if signature is None:
                raise ValueError(f"{self.path}: the revocation list is gone; what it revoked stays revoked")
            self.serials = self._read() | self.serials
            return True
