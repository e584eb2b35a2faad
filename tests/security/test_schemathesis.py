"""Schemathesis over the running API's /openapi.json, with a supervisor token and without:
no server error, invalid data rejected, auth never ignored, every status code and body as documented."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import start_console, stop_console

pytestmark = pytest.mark.integration
CHECKS = "not_a_server_error,negative_data_rejection,ignored_auth,status_code_conformance,response_schema_conformance"
ST = Path(sys.executable).parent / "schemathesis"


@pytest.fixture(scope="module")
def rc(tmp_path_factory):
    rc = start_console(tmp_path_factory.mktemp("schemathesis"))  # its own: the fuzzer e-stops and opens sessions
    yield rc
    stop_console(rc)


@pytest.mark.parametrize("auth", ["supervisor", "none"])
def test_schemathesis_finds_nothing(rc, auth, tmp_path):
    header = f"Authorization: Bearer {rc.supervisor_token}" if auth == "supervisor" else "X-No-Token: 1"
    cmd = [str(ST), "run", rc.api_url + "/openapi.json", "--checks", CHECKS, "--header", header,
           "--max-examples", "20", "--seed", "1", "--generation-deterministic", "--workers", "1",
           "--output-truncate", "false", "--report-dir", str(tmp_path)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    out = r.stdout + r.stderr
    assert r.returncode == 0, out[-6000:]
    assert " passed" in out and "failures" not in out.split("SUMMARY")[-1].lower(), out[-3000:]
