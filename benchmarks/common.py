"""What every benchmark shares: free loopback ports, waiting for a backend, writing the JSON result."""

from __future__ import annotations

import json
import socket
import subprocess
import time
from pathlib import Path

import httpx


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_healthy(base_url: str, proc: subprocess.Popen, timeout_s: float = 60.0, what: str = "backend") -> None:
    """Poll GET /api/health until 200; raise if `proc` exits or `timeout_s` passes first."""
    deadline = time.monotonic() + timeout_s
    while True:
        if proc.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"{what} did not become healthy (exit {proc.poll()})")
        try:
            if httpx.get(base_url + "/api/health", timeout=1.0).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.1)


def write_result(path: str | Path, result: dict) -> None:
    """Write the benchmark's JSON (creating folders) and echo it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(result, indent=2)
    path.write_text(text)
    print(text)
