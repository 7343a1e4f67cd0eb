"""`vitrina view --lan`: HTTPS with a certificate made here, on a loopback alias standing in for the
LAN address (127.0.0.2: no traffic leaves this machine); the Host check kept; the key kept private;
the verb prints the URL, a QR code and the certificate's fingerprint; without --lan, plain HTTP."""
import http.client
import os
import signal
import socket
import ssl
import stat
import subprocess
import sys
import threading

import pytest

from test_viewer import dynamic_asset  # noqa: F401
from vitrina.cli import main
from vitrina.viewer import ASSET_URL, ViewerConfig, make_server
from vitrina.viewer.tls import certificate, fingerprint, qr_text, tls_dir

LAN = "127.0.0.2"  # Linux routes all of 127/8 to the loopback interface


def client_context(cert_path) -> ssl.SSLContext:
    """A client that trusts exactly this certificate and checks that it names the address."""
    context = ssl.create_default_context(cafile=str(cert_path))
    context.check_hostname = True
    return context


def https_get(server, cert_path, path="/", host=None):
    conn = http.client.HTTPSConnection(LAN, server.server_address[1], timeout=10, context=client_context(cert_path))
    conn.putrequest("GET", path, skip_host=host is not None, skip_accept_encoding=True)
    if host is not None:
        conn.putheader("Host", host)
    conn.endheaders()
    version = conn.sock.version()
    response = conn.getresponse()
    body = response.read()
    conn.close()
    return response.status, body, version


@pytest.fixture
def config_home(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "config"))
    return tmp_path / "config"


def test_https_on_the_lan_address_with_the_certificate_made_here(dynamic_asset, config_home):  # noqa: F811
    server = make_server(dynamic_asset, ViewerConfig(host=LAN, port=0, open_browser=False, tls=True,
                                                     read_timeout=2.0))
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        port = server.server_address[1]
        cert_path = server.certificate
        assert server.url == f"https://{LAN}:{port}/" and server.server_address[0] == LAN
        status, body, version = https_get(server, cert_path, ASSET_URL)
        assert status == 200 and body == dynamic_asset.read_bytes() and version in ("TLSv1.2", "TLSv1.3")
        assert https_get(server, cert_path, "/", host=f"{LAN}:{port}")[0] == 200  # the LAN name is allowed
        for host in ("evil.example", f"evil.example:{port}", "192.168.1.5", f"{LAN}.nip.io"):  # rebinding
            status, body, _ = https_get(server, cert_path, ASSET_URL, host=host)
            assert status == 421 and b"VTRN" not in body, host
        assert https_get(server, cert_path, "/../server.py")[0] == 404  # the fixed routes, as over http
        # a client trusting another certificate refuses this one: the handshake really checks it
        other, _ = certificate("127.0.0.3", config_home / "other")
        with pytest.raises(ssl.SSLCertVerificationError):
            https_get(server, other)
        # plain HTTP gets no page, and the server goes on serving
        with socket.create_connection((LAN, port), timeout=10) as raw:
            raw.sendall(b"GET / HTTP/1.1\r\nHost: 127.0.0.2\r\n\r\n")
            try:
                answer = raw.recv(100)
            except ConnectionResetError:  # the handshake failed: the server closed at once
                answer = b""
            assert b"HTTP/1." not in answer
        assert https_get(server, cert_path)[0] == 200
    finally:
        server.shutdown()
        server.server_close()
    # the key is private to this user, in a private folder; the next start reuses the same certificate
    folder = tls_dir()
    assert folder == config_home / "vitrina" / "tls" and cert_path.parent == folder
    key = next(folder.glob("*.key"))
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700 and stat.S_IMODE(key.stat().st_mode) == 0o600
    again = make_server(dynamic_asset, ViewerConfig(host=LAN, port=0, open_browser=False, tls=True))
    again.server_close()
    assert fingerprint(again.certificate) == fingerprint(cert_path)


def test_view_verb_with_lan_prints_the_https_url_and_a_qr_code(dynamic_asset, config_home, tmp_path):  # noqa: F811
    env = dict(os.environ, XDG_CONFIG_HOME=str(config_home))
    proc = subprocess.Popen([sys.executable, "-m", "vitrina", "view", str(dynamic_asset), "--lan", LAN, "--port", "0",
                             "--no-open"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        lines = []
        while not lines or "fingerprint" not in lines[-1]:  # the URL, the QR code, the fingerprint: then serving
            lines.append(proc.stdout.readline())
            assert lines[-1], (lines, proc.stderr.read() if proc.poll() is not None else "")
        url = lines[0].split(" at ")[1].split()[0]
        cert_path = next((config_home / "vitrina" / "tls").glob("*.crt"))
        port = int(url.rstrip("/").rsplit(":", 1)[1])
        conn = http.client.HTTPSConnection(LAN, port, timeout=10, context=client_context(cert_path))
        conn.request("GET", ASSET_URL)
        assert conn.getresponse().read() == dynamic_asset.read_bytes()
        conn.close()
    finally:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=20)
    text = "".join(lines) + out
    assert url == f"https://{LAN}:{port}/"
    qr = "".join(lines[1:-1]).rstrip("\n")  # half-block characters, two rows of modules a line
    assert qr == qr_text(url) and qr.count("\n") >= 14 and len({len(row) for row in qr.splitlines()}) == 1
    assert fingerprint(cert_path) in text and proc.returncode == 0 and "Traceback" not in err
    for args in (["--lan", "not-an-address"], ["--lan", LAN, "--host", "0.0.0.0"]):
        assert main(["view", str(dynamic_asset), "--no-open", "--port", "0", *args]) == 1
