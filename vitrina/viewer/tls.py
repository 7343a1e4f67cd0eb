"""HTTPS for `vitrina view --lan`: a self-signed certificate made on this machine for its LAN address.

WebXR needs a secure context, which a page from another machine has only over https; a headset's
browser accepts a self-signed certificate after one warning (the fingerprint printed beside the URL
tells it is this one). The key never leaves this machine: it is kept, with the certificate, in the
per-user folder ``$XDG_CONFIG_HOME/vitrina/tls`` (``~/.config/vitrina/tls``), readable by the user
alone, and reused while it is valid for the address, so the headset's exception keeps working.
"""
from __future__ import annotations

import datetime
import ipaddress
import os
import socket
import ssl
from pathlib import Path

from vitrina.errors import VitrinaError

VALID_DAYS = 365
RENEW_DAYS = 7  # a certificate this close to its end is made anew


def tls_dir() -> Path:
    base = os.environ.get("XDG_CONFIG_HOME") or Path.home() / ".config"
    return Path(base) / "vitrina" / "tls"


def lan_address() -> str:
    """This machine's address on its LAN: that of the interface a packet to a private address would
    leave by (a UDP socket's connect sends nothing)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.connect(("10.255.255.255", 1))
            address = s.getsockname()[0]
        except OSError:
            address = ""
    if not address or address.startswith("127.") or address == "0.0.0.0":
        raise VitrinaError("--lan: this machine has no LAN address (no network interface is up); join the "
                           "headset's Wi-Fi, or give the address: --lan 192.168.1.20")
    return address


def _valid_for(cert_path: Path, address: str) -> bool:
    from cryptography import x509

    try:
        cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
        names = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except (OSError, ValueError, x509.ExtensionNotFound):
        return False
    soon = datetime.datetime.now(datetime.timezone.utc) + datetime.timedelta(days=RENEW_DAYS)
    return ipaddress.ip_address(address) in names.get_values_for_type(x509.IPAddress) and \
        cert.not_valid_after_utc > soon


def _write_private(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` readable by this user alone (created so, never widened), then rename."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def certificate(address: str, folder: Path | None = None) -> tuple[Path, Path]:
    """(certificate, key) PEM files for ``address`` (an IP literal), made on first use and kept in
    ``folder`` (default :func:`tls_dir`, created mode 0700)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    folder = Path(folder) if folder is not None else tls_dir()
    stem = f"viewer-{ipaddress.ip_address(address).exploded.replace(':', '-')}"
    cert_path, key_path = folder / f"{stem}.crt", folder / f"{stem}.key"
    try:
        folder.mkdir(mode=0o700, parents=True, exist_ok=True)
        os.chmod(folder, 0o700)  # an existing folder too: it holds private keys
        if key_path.exists() and _valid_for(cert_path, address):
            return cert_path, key_path
        key = ec.generate_private_key(ec.SECP256R1())
        name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"vitrina view {address}")])
        now = datetime.datetime.now(datetime.timezone.utc)
        cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
                .serial_number(x509.random_serial_number())
                .not_valid_before(now - datetime.timedelta(minutes=5))  # a headset clock a little behind
                .not_valid_after(now + datetime.timedelta(days=VALID_DAYS))
                .add_extension(x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address(address))]),
                               critical=False)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
                .sign(key, hashes.SHA256()))
        _write_private(key_path, key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                                   serialization.NoEncryption()))
        _write_private(cert_path, cert.public_bytes(serialization.Encoding.PEM))
    except OSError as exc:
        raise VitrinaError(f"--lan: cannot keep the certificate in {folder} ({exc.strerror or exc}); "
                           "set XDG_CONFIG_HOME to a folder you can write") from None
    return cert_path, key_path


def fingerprint(cert_path: Path) -> str:
    """SHA-256 of the certificate, as browsers show it (AB:CD:...)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes

    digest = x509.load_pem_x509_certificate(Path(cert_path).read_bytes()).fingerprint(hashes.SHA256())
    return ":".join(f"{b:02X}" for b in digest)


def server_context(address: str, folder: Path | None = None) -> tuple[ssl.SSLContext, Path]:
    """A TLS server context with this machine's certificate for ``address``, and the certificate's path."""
    cert_path, key_path = certificate(address, folder)
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    context.minimum_version = ssl.TLSVersion.TLSv1_2
    context.load_cert_chain(cert_path, key_path)
    return context, cert_path


def qr_text(url: str) -> str:
    """``url`` as a QR code in terminal block characters (a headset's camera or a phone reads it)."""
    import io

    import segno

    out = io.StringIO()
    segno.make(url, micro=False).terminal(out=out, compact=True)
    return out.getvalue().rstrip("\n")
