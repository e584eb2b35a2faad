"""TLS beyond loopback: the API over HTTPS with a throwaway CA (trustme), the console through it,
and no plain HTTP on a non-loopback bind unless asked for."""

from __future__ import annotations

import os
import ssl
import subprocess

import httpx
import pytest
import trustme

from tests.conftest import CLI, REPO, start_console, stop_console

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def ca_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("tls")
    ca = trustme.CA()
    cert = ca.issue_cert("127.0.0.1", "localhost")
    paths = {"ca": d / "ca.pem", "cert": d / "cert.pem", "key": d / "key.pem"}
    ca.cert_pem.write_to_path(str(paths["ca"]))
    cert.cert_chain_pems[0].write_to_path(str(paths["cert"]))
    for pem in cert.cert_chain_pems[1:]:
        pem.write_to_path(str(paths["cert"]), append=True)
    cert.private_key_pem.write_to_path(str(paths["key"]))
    return paths


def test_the_api_and_console_serve_https_with_a_verified_certificate(tmp_path, ca_files):
    rc = start_console(tmp_path, "--tls-cert", str(ca_files["cert"]), "--tls-key", str(ca_files["key"]),
                       "--tls-ca", str(ca_files["ca"]))
    try:
        ca = ssl.create_default_context(cafile=str(ca_files["ca"]))
        assert rc.api_url.startswith("https://")
        r = httpx.get(rc.api_url + "/api/state", headers=rc.headers(), verify=ca, timeout=10)
        assert r.status_code == 200, r.text
        with pytest.raises(httpx.HTTPError):  # plain HTTP on the TLS port: no answer
            httpx.get(rc.api_url.replace("https", "http") + "/api/health", timeout=5)
        with pytest.raises(httpx.ConnectError):  # a client that does not trust the CA refuses the server
            httpx.get(rc.api_url + "/api/health", timeout=5)
        login = httpx.get(rc.console_url, verify=ca, timeout=10)
        assert login.status_code == 303
        cookie = login.headers["set-cookie"]
        attrs = {a.strip().lower() for a in cookie.split(";")[1:]}
        assert {"httponly", "samesite=strict", "secure"} <= attrs, cookie  # an https cookie never goes out in clear
        # The console (a child of `run`) reaches the API over TLS with the CA it was given.
        assert "console: viser on" in rc.log() and "backend unreachable" not in rc.log()
    finally:
        stop_console(rc)


def test_a_non_loopback_bind_needs_tls_or_an_explicit_insecure_http(tmp_path):
    env = dict(os.environ, NEEDLE_CONSOLE_DATA=str(tmp_path / "data"), NEEDLE_CONSOLE_TOKEN="sup-" + "a" * 20,
               NEEDLE_CONSOLE_ALLOWED_HOSTS="console.lab.example")
    r = subprocess.run([str(CLI), "backend", "--host", "0.0.0.0", "--api-port", "0"], env=env, cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "TLS" in r.stderr and "--insecure-http" in r.stderr, r.stderr
