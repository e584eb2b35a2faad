"""The viser console answers only the API's /console/ proxy: every HTTP request and WebSocket
upgrade without `X-Needle-Console-Secret: <secret>` is refused (403) before any handshake.

Why a wrapper: viser (1.1.1) has no authentication hook and does no Origin/Host check; any
page or process that reaches its port could load the client, open a WebSocket, press
"Membrane detected" (the console POSTs /api/press with the operator token it holds) or set any
property of a control. Its server (viser/infra/_infra.py) calls
`websockets.asyncio.server.serve(..., process_request=viser_http_server, ...)`, and that
`process_request` hook sees every HTTP request and every upgrade first. `install` puts a check
in front of it: it replaces the `websockets` name *in viser's _infra module only* by a view of
the real package whose `asyncio.server.serve` composes the check with viser's hook (nothing
else in the process is changed). It must run before `viser.ViserServer(...)` is built;
`verify` then probes the running server, so a viser upgrade that serves some other way fails
closed (the console refuses to run) instead of silently serving everyone.
"""

from __future__ import annotations

import hmac
import http
import inspect
import os

SECRET_HEADER = "X-Needle-Console-Secret"
SECRET_ENV = "NEEDLE_CONSOLE_CONSOLE_SECRET"
MIN_SECRET_CHARS = 16
LOOPBACK = "127.0.0.1"  # the only address viser is ever bound to


class GuardError(RuntimeError):
    """The console cannot run guarded (no secret, a foreign bind address, a guard that does not hold)."""


def secret_from_env(env=None) -> str:
    secret = (os.environ if env is None else env).get(SECRET_ENV, "")
    if len(secret) < MIN_SECRET_CHARS:
        raise GuardError(f"{SECRET_ENV} is {'missing' if not secret else 'too short'}: the console needs the secret "
                         f"(at least {MIN_SECRET_CHARS} characters) it shares with the API's /console/ proxy; "
                         "start it with `needle-console run`, which passes it")
    return secret


def secret_matches(presented: str | None, secret: str) -> bool:
    """Constant-time comparison of a presented header value with the secret."""
    if presented is None:
        return False
    return hmac.compare_digest(presented.encode("utf-8", "surrogateescape"), secret.encode("utf-8", "surrogateescape"))


def guard_process_request(secret: str, inner):
    """`process_request` for websockets' serve: 403 unless the request carries the secret, else `inner`'s answer."""

    def check(connection, request):
        if not secret_matches(request.headers.get(SECRET_HEADER), secret):
            return connection.respond(http.HTTPStatus.FORBIDDEN, "Forbidden: open the console through the API's "
                                                                 "/console/ page.\n")
        return inner(connection, request) if inner is not None else None  # (websockets awaits a coroutine)

    return check


class _View:
    """A module seen with some (dotted) attributes replaced; every other attribute is the module's."""

    def __init__(self, module, overrides: dict[str, object]) -> None:
        self._module = module
        self._overrides = overrides

    def __getattr__(self, name: str):
        if name in self._overrides:
            return self._overrides[name]
        prefix = name + "."
        sub = {k[len(prefix):]: v for k, v in self._overrides.items() if k.startswith(prefix)}
        value = getattr(self._module, name)
        return _View(value, sub) if sub else value


def install(secret: str):
    """Make every viser server built after this refuse requests without the secret and bind
    only to 127.0.0.1. Returns the guarded `serve` (what viser's _infra now calls)."""
    import websockets
    import websockets.asyncio.server
    from viser.infra import _infra

    current = _infra.websockets
    if isinstance(current, _View):
        current = current._module
    real_serve = websockets.asyncio.server.serve

    def guarded_serve(handler, host=None, port=None, *args, process_request=None, **kwargs):
        if host != LOOPBACK:
            raise GuardError(f"viser asked to bind {host!r}; the console binds {LOOPBACK} only")
        return real_serve(handler, host, port, *args, process_request=guard_process_request(secret, process_request),
                          **kwargs)

    if "process_request" not in inspect.signature(real_serve).parameters:
        raise GuardError("websockets' serve() has no process_request hook: cannot guard viser")
    _infra.websockets = _View(current, {"asyncio.server.serve": guarded_serve})
    return guarded_serve


def verify(port: int, secret: str, timeout_s: float = 5.0) -> None:
    """Probe the running viser server: without the secret it must answer 403, with it 200."""
    import httpx

    url = f"http://{LOOPBACK}:{port}/"
    try:
        with httpx.Client(timeout=timeout_s, trust_env=False) as c:
            bare = c.get(url).status_code
            ok = c.get(url, headers={SECRET_HEADER: secret}).status_code
    except httpx.HTTPError as exc:
        raise GuardError(f"the viser server did not answer its guard check ({type(exc).__name__})") from None
    if bare != 403 or ok != 200:
        raise GuardError(f"the viser guard does not hold (without the secret: {bare}, with it: {ok}); refusing to run")
