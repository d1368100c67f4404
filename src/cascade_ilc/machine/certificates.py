"""Self-signed certificates for an encrypted OPC UA connection (Basic256Sha256)."""

from __future__ import annotations

import datetime
import ipaddress
import os
from pathlib import Path

from .._arrays import integer
from .config import MachineError

__all__ = ["certificate_uri", "make_certificate"]


def make_certificate(
    certificate: str | os.PathLike,
    private_key: str | os.PathLike,
    *,
    uri: str,
    common_name: str = "cascade-ilc",
    hosts: tuple[str, ...] = ("localhost", "127.0.0.1"),
    days: int = 365,
) -> tuple[Path, Path]:
    """Write a self-signed application certificate (DER) and its RSA key (PEM).

    The certificate names the application ``uri`` and the ``hosts`` (DNS names or IP
    addresses) in its subject alternative names, as OPC UA requires, and may sign
    and encrypt (key usages of an OPC UA application instance certificate).

    Parameters
    ----------
    certificate, private_key : str or os.PathLike
        Files to write.
    uri : str
        Application URI, e.g. ``"urn:cascade-ilc:controller"``.
    common_name : str, optional
        Subject common name.
    hosts : tuple of str, optional
        Host names and addresses the certificate is for.
    days : int, optional
        Validity.

    Returns
    -------
    tuple of pathlib.Path
        The certificate and key files.
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import rsa
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    if not isinstance(uri, str) or not uri:
        raise MachineError(f"uri must be a non-empty string, got {uri!r}")
    integer("days", days, MachineError, minimum=1)
    key = rsa.generate_private_key(public_exponent=65537, key_size=2048)
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])
    alt: list[x509.GeneralName] = [x509.UniformResourceIdentifier(uri)]
    for host in hosts:
        try:
            alt.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            alt.append(x509.DNSName(host))
    now = datetime.datetime.now(datetime.UTC)
    usage = x509.KeyUsage(
        digital_signature=True, content_commitment=True, key_encipherment=True,
        data_encipherment=True, key_agreement=False, key_cert_sign=True, crl_sign=False,
        encipher_only=False, decipher_only=False,
    )  # fmt: skip
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.SubjectAlternativeName(alt), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(usage, critical=True)
        .add_extension(
            x509.ExtendedKeyUsage(
                [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
            ),
            critical=False,
        )
        .sign(key, hashes.SHA256())
    )
    cert_path, key_path = Path(certificate), Path(private_key)
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.DER))
    key_path.write_bytes(
        key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.TraditionalOpenSSL,
            serialization.NoEncryption(),
        )
    )
    key_path.chmod(0o600)
    return cert_path, key_path


def certificate_uri(certificate: str | os.PathLike) -> str:
    """The application URI a certificate (DER or PEM) names.

    Parameters
    ----------
    certificate : str or os.PathLike
        The certificate file.

    Returns
    -------
    str
        Its first URI subject alternative name.
    """
    from cryptography import x509

    data = Path(certificate).read_bytes()
    try:
        cert = (
            x509.load_pem_x509_certificate(data)
            if data.startswith(b"-----")
            else x509.load_der_x509_certificate(data)
        )
        alt = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        uris = alt.get_values_for_type(x509.UniformResourceIdentifier)
    except (ValueError, x509.ExtensionNotFound) as exc:
        raise MachineError(
            f"{certificate}: not a certificate with an application URI ({exc})"
        ) from None
    if not uris:
        raise MachineError(f"{certificate}: the certificate names no application URI")
    return uris[0]
