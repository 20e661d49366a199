"""uvicorn's two HTTP protocols, with the one answer the app cannot give itself named.

httptools keeps a URL's parts as 16-bit offsets, so a URL over 65,535 bytes is refused by the
parser, before any route sees it, with uvicorn's bare 400 "Invalid HTTP request received.";
h11 refuses a request head over its buffer (set to the same 64 KiB here) alike. These
subclasses answer that 400 saying which limit it was and where a long ``/sql`` query goes
(``POST /sql`` with a JSON body); any other unparsable request keeps uvicorn's answer.
``drivecast serve`` and the tests' servers run on them (``protocol``).
"""

from __future__ import annotations

from functools import cache

MAX_URL_BYTES = 65535  # httptools' (llhttp's URL parser: 16-bit offsets)
MAX_HEAD_BYTES = 65536  # h11's receive buffer for a request's line and headers
TOO_LONG = (
    "The request's URL or head is over 65535 bytes, the most this server reads. Send a long "
    'query as POST /sql with a JSON body: {"q": "SELECT ...", "format": "json"}.'
)


@cache
def protocol(http: str) -> type:
    """The protocol class of uvicorn's ``http`` choice ("httptools" or "h11"); imported on
    demand, as httptools may not be installed."""
    if http == "httptools":
        from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

        class HttpTools(HttpToolsProtocol):
            def send_400_response(self, msg: str) -> None:
                if len(getattr(self, "url", b"")) > MAX_URL_BYTES:
                    msg = TOO_LONG
                super().send_400_response(msg)

        return HttpTools
    if http == "h11":
        from uvicorn.protocols.http.h11_impl import H11Protocol

        class H11(H11Protocol):
            def send_400_response(self, msg: str) -> None:
                if len(self.conn.trailing_data[0]) >= MAX_HEAD_BYTES:
                    msg = TOO_LONG
                super().send_400_response(msg)

        return H11
    raise ValueError(f"no HTTP protocol {http!r} (httptools or h11)")


def uvicorn_options(http: str) -> dict:
    """What uvicorn.Config takes for these protocols (h11's buffer set to ``MAX_HEAD_BYTES``)."""
    return {"http": protocol(http), "h11_max_incomplete_event_size": MAX_HEAD_BYTES}
