"""The profile's certificate authority: an in-memory CA that issues every role's key.

:class:`CertificateAuthority` creates a self-signed ECDSA P-256 CA whose private key
lives only in memory for one ``cbfswarm security init``, and issues each role a key and
a certificate (client and server use) signed by it. Needs the ``cryptography`` package
(the ``secure`` extra); :func:`x509_module` says so when it is missing.
"""

from __future__ import annotations

import datetime
import ipaddress
from collections.abc import Sequence
from typing import Any

from cbfswarm.errors import MissingExtraError

__all__ = ["CertificateAuthority", "x509_module"]


def x509_module() -> Any:
    """``cryptography.x509``; MissingExtraError when the package is not installed."""
    try:
        from cryptography import x509
    except ModuleNotFoundError:
        raise MissingExtraError(
            "secure",
            "the secured profile needs the 'cryptography' package: pip install 'cbfswarm[secure]'",
        ) from None
    return x509


class CertificateAuthority:
    """An in-memory CA (its private key never touches the disk).

    Args:
        name: The CA's common name.
        days: Validity of the CA and of every certificate it issues.
    """

    def __init__(self, name: str, days: int) -> None:
        x509 = x509_module()
        from cryptography.hazmat.primitives import hashes
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import NameOID

        self._now = datetime.datetime.now(datetime.UTC)
        self._not_after = self._now + datetime.timedelta(days=days)
        self._key = ec.generate_private_key(ec.SECP256R1())
        self.name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
        public = self._key.public_key()
        self.certificate = (
            x509.CertificateBuilder()
            .subject_name(self.name)
            .issuer_name(self.name)
            .public_key(public)
            .serial_number(x509.random_serial_number())
            .not_valid_before(self._now - datetime.timedelta(minutes=5))
            .not_valid_after(self._not_after)
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(_key_usage(ca=True), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(public), critical=False)
            .sign(self._key, hashes.SHA256())
        )

    @property
    def not_after(self) -> datetime.datetime:
        """End of validity of the CA and of every certificate it issues."""
        return self._not_after

    def issue(self, common_name: str, hosts: Sequence[str]) -> tuple[bytes, bytes]:
        """(certificate PEM, PKCS#8 private key PEM) for ``common_name``; ``hosts`` go
        into the subject alternative names (what a client checks the router against)."""
        x509 = x509_module()
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

        key = ec.generate_private_key(ec.SECP256R1())
        names: list[Any] = []
        for host in dict.fromkeys([common_name, *hosts]):
            try:
                names.append(x509.IPAddress(ipaddress.ip_address(host)))
            except ValueError:
                names.append(x509.DNSName(host))
        certificate = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)]))
            .issuer_name(self.name)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(self._now - datetime.timedelta(minutes=5))
            .not_valid_after(self._not_after)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(_key_usage(ca=False), critical=True)
            .add_extension(
                x509.ExtendedKeyUsage(
                    [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
                ),
                critical=False,
            )
            .add_extension(x509.SubjectAlternativeName(names), critical=False)
            .add_extension(
                x509.AuthorityKeyIdentifier.from_issuer_public_key(self._key.public_key()),
                critical=False,
            )
            .sign(self._key, hashes.SHA256())
        )
        key_pem = key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )
        return certificate.public_bytes(serialization.Encoding.PEM), key_pem

    def certificate_pem(self) -> bytes:
        """The CA certificate (PEM), what every role verifies the others against."""
        from cryptography.hazmat.primitives import serialization

        return bytes(self.certificate.public_bytes(serialization.Encoding.PEM))


def _key_usage(*, ca: bool) -> Any:
    x509 = x509_module()
    return x509.KeyUsage(
        digital_signature=True,
        content_commitment=False,
        key_encipherment=False,
        data_encipherment=False,
        key_agreement=False,
        key_cert_sign=ca,
        crl_sign=ca,
        encipher_only=False,
        decipher_only=False,
    )
