"""``--secure --tls``: a private certificate authority per team, and one certificate per process.

The team's CA signs one certificate for the router (server authentication, its names: the
loopback address, ``localhost``, this host's name and whatever ``--tls-name`` adds; client
authentication too, for a router that joins another with ``--connect``) and one
per process (client authentication, common name = the process's user: ``robot-<i>``,
``plant``, ``operator``). Zenoh's TLS transport (``transport/link/tls``) then runs with
``enable_mtls``: a client that has no certificate of this team's CA cannot even open a
link, before any password is asked for. Every key is an ECDSA P-256 key written with mode
0600; the CA's key stays in the credentials directory (the router's side) so the router's
certificate can be issued again for new names.

The standard library cannot write X.509 certificates (``ssl`` only reads them), so this
uses the ``cryptography`` package.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import socket
from collections.abc import Iterable
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
from fdir.cli.launch.secure import ROUTER_USER, TlsFiles, write_private

CA_CERT = "ca.pem"
CA_KEY = "ca.key"
ROUTER = ROUTER_USER
VALID_DAYS = 365

def _key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _write_key(key: ec.EllipticCurvePrivateKey, path: Path) -> None:
    write_private(path, key.private_bytes(serialization.Encoding.PEM,
                                          serialization.PrivateFormat.PKCS8,
                                          serialization.NoEncryption()).decode())


def _write_cert(cert: x509.Certificate, path: Path) -> None:
    write_private(path, cert.public_bytes(serialization.Encoding.PEM).decode())


def _name(cn: str, team: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, f"fdir team {team}"),
                      x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _builder(subject: x509.Name, issuer: x509.Name, public: ec.EllipticCurvePublicKey
             ) -> x509.CertificateBuilder:
    now = dt.datetime.now(dt.UTC)
    return (x509.CertificateBuilder().subject_name(subject).issuer_name(issuer)
            .public_key(public).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(now + dt.timedelta(days=VALID_DAYS))
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(public), critical=False))


def create_ca(directory: Path, team: str) -> None:
    """A new CA for ``team`` (``ca.pem``, ``ca.key``), replacing any earlier one."""
    key = _key()
    name = _name(f"fdir team {team} CA", team)
    cert = (_builder(name, name, key.public_key())
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True,
                                         crl_sign=True, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False,
                                         decipher_only=False), critical=True)
            .sign(key, hashes.SHA256()))
    _write_key(key, directory / CA_KEY)
    _write_cert(cert, directory / CA_CERT)


def _load_ca(directory: Path) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    try:
        cert = x509.load_pem_x509_certificate((directory / CA_CERT).read_bytes())
        key = serialization.load_pem_private_key((directory / CA_KEY).read_bytes(), None)
    except (OSError, ValueError) as exc:
        raise ValueError(f"TLS: the team CA in {directory} is unreadable ({exc})") from None
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise ValueError(f"TLS: {directory / CA_KEY} is not an EC key")
    return cert, key


def issue(directory: Path, user: str, team: str, *, server_names: Iterable[str] = ()
          ) -> TlsFiles:
    """A certificate and key for ``user`` signed by the team's CA in ``directory``
    (``<user>.pem``, ``<user>.key``). ``server_names``: the router's, the names and
    addresses clients reach it by (then it is a server certificate)."""
    ca_cert, ca_key = _load_ca(directory)
    key = _key()
    b = (_builder(_name(user, team), ca_cert.subject, key.public_key())
         .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
         .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(
             ca_key.public_key()), critical=False))
    names = list(dict.fromkeys(server_names))
    usage = [ExtendedKeyUsageOID.CLIENT_AUTH]
    if names:
        b = b.add_extension(x509.SubjectAlternativeName([_general_name(n) for n in names]),
                            critical=False)
        # A router also joins another router with it (fdir router --connect): a client too.
        usage.insert(0, ExtendedKeyUsageOID.SERVER_AUTH)
    b = b.add_extension(x509.ExtendedKeyUsage(usage), critical=False)
    cert = b.sign(ca_key, hashes.SHA256())
    files = TlsFiles(directory / CA_CERT, directory / f"{user}.pem", directory / f"{user}.key")
    _write_key(key, files.key)
    _write_cert(cert, files.cert)
    return files


def _general_name(name: str) -> x509.GeneralName:
    try:
        return x509.IPAddress(ipaddress.ip_address(name.strip("[]")))
    except ValueError:
        return x509.DNSName(name)


def router_names(endpoints: Iterable[str], extra: Iterable[str] = ()) -> list[str]:
    """The names the router's certificate must carry: loopback, ``localhost``, this host's
    name, every concrete host of ``endpoints`` (not a wildcard such as 0.0.0.0) and
    ``extra`` (``--tls-name``: how remote machines reach it)."""
    names = ["127.0.0.1", "localhost", socket.gethostname()]
    for e in endpoints:
        host = e.split("/", 1)[-1].rsplit(":", 1)[0].split("#", 1)[0]
        if host and host not in ("0.0.0.0", "[::]", "::"):
            names.append(host.strip("[]"))
    names.extend(extra)
    return [n for n in dict.fromkeys(names) if n]
