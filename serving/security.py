"""Who may call the server, and with what: one ASGI middleware in front of every route.

Three checks, in this order, each a 4xx naming what to change:

- **Host** (400): the ``Host`` header must name this server: ``localhost``, ``127.0.0.1``,
  ``::1``, the address it listens on (unless that is every address, ``0.0.0.0``), or a name of
  ``allowed_hosts`` (``--allowed-hosts``; ``*`` turns the check off). A DNS-rebinding page, a
  site whose name its owner made resolve to 127.0.0.1, sends its own name, so a user's browser
  cannot be made to read the API or ``/sql`` from it.
- **Token** (401): with ``token`` set (``--token``, ``DRIVECAST_TOKEN``), every request but
  ``/healthz`` carries it, as ``Authorization: Bearer TOKEN`` (scripts) or as the password of
  HTTP Basic (a browser asks for it once, so the pages work too), compared in constant time.
- **Content type** (415): every POST says its body's type: ``application/json``, or for
  ``:predict_frames`` ``application/x-tfrecord`` (or ``application/octet-stream``). A web page
  can post across sites without a CORS preflight only as ``text/plain``, a form or multipart;
  none of those reaches a route, and the server answers no preflight (it sends no CORS
  headers), so no page can post to it from a user's browser.
"""

from __future__ import annotations

import base64
import binascii
import hmac
from typing import Any

from fastapi.responses import JSONResponse

from serving.settings import Settings

LOCAL_NAMES = ("localhost", "127.0.0.1", "::1")
EVERY_ADDRESS = ("0.0.0.0", "::", "")
OPEN_PATHS = frozenset({"/healthz"})  # a liveness probe needs no token
JSON = "application/json"
FRAMES_TYPES = ("application/x-tfrecord", "application/octet-stream")
FRAMES_SUFFIX = ":predict_frames"
BODY_METHODS = frozenset({"POST", "PUT", "PATCH"})


def allowed_hosts(settings: Settings) -> frozenset[str]:
    """The Host names ``settings`` answers (lower case, no port); ``*`` among them: any."""
    names = set(LOCAL_NAMES) | {h.strip().lower() for h in settings.allowed_hosts if h.strip()}
    if settings.host not in EVERY_ADDRESS:
        names.add(settings.host.lower().strip("[]"))
    return frozenset(names)


def host_name(value: str) -> str:
    """The name of a ``Host`` header value: lower case, without its port or IPv6 brackets."""
    value = value.strip().lower()
    if value.startswith("["):  # [::1]:8000
        return value[1 : value.find("]")] if "]" in value else value
    return value.rsplit(":", 1)[0] if value.count(":") == 1 else value


def bearer_or_basic(header: str) -> str | None:
    """The token an ``Authorization`` header carries: a Bearer token, or Basic's password."""
    scheme, _, value = header.strip().partition(" ")
    if scheme.lower() == "bearer":
        return value.strip()
    if scheme.lower() == "basic":
        try:
            decoded = base64.b64decode(value.strip(), validate=True).decode("utf-8")
        except (binascii.Error, ValueError):
            return None
        return decoded.partition(":")[2]
    return None


def _problem(status: int, detail: str, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse({"detail": detail}, status_code=status, headers=headers)


class Guard:
    """ASGI middleware: the Host, token and content-type checks of the module docstring."""

    def __init__(self, app: Any, settings: Settings) -> None:
        self.app = app
        self.hosts = allowed_hosts(settings)
        self.token = settings.token.get_secret_value().encode() if settings.token else None

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        refusal = self.refusal(scope)
        if refusal is not None:
            return await refusal(scope, receive, send)
        await self.app(scope, receive, send)

    def refusal(self, scope: dict) -> JSONResponse | None:
        """The answer refusing this request, or None to let it through."""
        headers = {k.lower(): v for k, v in scope["headers"]}
        host = headers.get(b"host", b"").decode("latin-1")
        if "*" not in self.hosts and host_name(host) not in self.hosts:
            names = ", ".join(sorted(self.hosts))
            return _problem(
                400,
                f"Host {host!r} is not a name of this server ({names}); start it with "
                f"--allowed-hosts NAME to answer another",
            )
        if self.token is not None and scope["path"] not in OPEN_PATHS:
            given = bearer_or_basic(headers.get(b"authorization", b"").decode("latin-1"))
            if given is None or not hmac.compare_digest(given.encode(), self.token):
                return _problem(
                    401,
                    "this server needs its token: Authorization: Bearer TOKEN (or TOKEN as the "
                    "password of HTTP Basic)",
                    {"www-authenticate": 'Bearer realm="drivecast", Basic realm="drivecast"'},
                )
        if scope["method"] in BODY_METHODS:
            given = headers.get(b"content-type", b"").decode("latin-1")
            media = given.split(";", 1)[0].strip().lower()
            wanted = FRAMES_TYPES if scope["path"].endswith(FRAMES_SUFFIX) else (JSON,)
            if media not in wanted:
                return _problem(
                    415,
                    f"send the body as Content-Type: {' or '.join(wanted)} (not {given or 'none'})",
                )
        return None
