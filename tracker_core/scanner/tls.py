"""TLS for the scanner link: the simulator's self-signed certificate and the client's SSL context.

Real scanners use self-signed certificates. The client verifies the server against a configured
certificate (or CA) file; turning verification off is an explicit option that is logged every time.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import logging
import ssl
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SelfSignedCertificate:
    """A PEM certificate and its private key (PEM, unencrypted)."""

    cert_pem: bytes
    key_pem: bytes

    def write(self, cert_path: str | Path, key_path: str | Path | None = None) -> None:
        Path(cert_path).write_bytes(self.cert_pem)
        if key_path is not None:
            kp = Path(key_path)
            kp.write_bytes(self.key_pem)
            kp.chmod(0o600)


def generate_self_signed(hosts: tuple[str, ...] = ("127.0.0.1", "localhost"), days: int = 30,
                         common_name: str = "needle-console simulated scanner") -> SelfSignedCertificate:
    """A fresh EC P-256 self-signed server certificate with ``hosts`` as subject alternative names."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])
    sans: list[x509.GeneralName] = []
    for h in hosts:
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            sans.append(x509.DNSName(h))
    now = dt.datetime.now(dt.UTC)
    ski = x509.SubjectKeyIdentifier.from_public_key(key.public_key())
    cert = (
        x509.CertificateBuilder()
        .subject_name(name).issuer_name(name).public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.SubjectAlternativeName(sans), critical=False)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, key_encipherment=False,
                                     content_commitment=False, data_encipherment=False, key_agreement=False,
                                     crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
        .add_extension(ski, critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ski), critical=False)
        .sign(key, hashes.SHA256())
    )
    return SelfSignedCertificate(
        cert_pem=cert.public_bytes(serialization.Encoding.PEM),
        key_pem=key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                  serialization.NoEncryption()),
    )


def client_ssl_context(ca_file: str | Path | None = None, *, insecure: bool = False,
                       ca_pem: bytes | None = None) -> ssl.SSLContext:
    """The client's context: verify against ``ca_file`` / ``ca_pem``; or, only if ``insecure``, verify nothing.

    Raises ``ValueError`` when neither a certificate nor the insecure flag is given, so that turning
    verification off is always a decision someone made.
    """
    if ca_file is not None or ca_pem is not None:
        ctx = ssl.create_default_context(ssl.Purpose.SERVER_AUTH)
        if ca_file is not None:
            p = Path(ca_file)
            if not p.is_file():
                raise ValueError(f"scanner CA/certificate file {p} does not exist")
            try:
                ctx.load_verify_locations(cafile=str(p))
            except ssl.SSLError as exc:
                raise ValueError(f"scanner CA/certificate file {p} is not a PEM certificate ({exc})") from exc
        if ca_pem is not None:
            ctx.load_verify_locations(cadata=ca_pem.decode("ascii"))
        return ctx
    if insecure:
        log.warning("scanner TLS verification is OFF (insecure flag set): the scanner's identity is not checked")
        ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
        ctx.check_hostname = False
        ctx.verify_mode = ssl.CERT_NONE
        return ctx
    raise ValueError("scanner TLS: give a certificate/CA file to verify against, or set the insecure flag explicitly")
