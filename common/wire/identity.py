"""An actor's proof, in its hello, that it holds the certificate of the name it registers under (the secure
profile, deploy/pki.py). Zenoh's access control cannot tie a key such as `gradients/<actor>` to the caller's
certificate, and a received sample carries no authenticated sender. So the learner checks this proof once, at
the hello. Its welcome, which only the querier receives, then carries a secret token, and every update and
stats message must carry that token (docs/protocol.md).

The signature covers the run and the name. It travels only inside the TLS link to the learner, and the
access control lets no actor declare a queryable on the hello key (deploy/pki.py), so nobody else sees it to
replay it.
"""

from __future__ import annotations

import datetime
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

from common.logs import shown


class IdentityError(ValueError):
    """A hello whose proof of identity fails; the reason is safe to log and to send back."""


def _signed_bytes(run: str, actor: str) -> bytes:
    return f"usfnav hello\0{run}\0{actor}".encode()


def prove(folder: str | Path, run: str, actor: str) -> dict[str, bytes]:
    """The proof an actor with the identity in `folder` (cert.pem, key.pem) sends in its hello."""
    folder = Path(folder)
    key = serialization.load_pem_private_key((folder / "key.pem").read_bytes(), password=None)
    signature = key.sign(_signed_bytes(run, actor), ec.ECDSA(hashes.SHA256()))
    return {"certificate": (folder / "cert.pem").read_bytes(), "signature": signature}


def verify(proof: object, ca: x509.Certificate, run: str, actor: str) -> None:
    """Returns when `proof` shows that its sender holds a certificate that `ca` signed for `actor`."""
    if not isinstance(proof, dict) or set(proof) != {"certificate", "signature"}:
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
    public_key = cert.public_key()
    if not isinstance(public_key, ec.EllipticCurvePublicKey):
        raise IdentityError("proof: an ECDSA certificate is expected (usfnav secure init)")
    try:
        public_key.verify(signature, _signed_bytes(run, actor), ec.ECDSA(hashes.SHA256()))
    except InvalidSignature:
        raise IdentityError("proof: the signature does not match the certificate") from None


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
