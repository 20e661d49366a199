"""A load generator for the serving tests: ``clients`` asyncio loops each sending one heavy
``/sql`` query after another for ``seconds``, as the issue's probe did; run as its own process
(``python sql_load.py URL CLIENTS SECONDS QUERY``) so that its requests do not share the
interpreter lock with a server under test. Prints the answers' status counts as JSON."""

from __future__ import annotations

import asyncio
import collections
import json
import sys
import time

import httpx


async def main(url: str, clients: int, seconds: float, query: str) -> dict[str, int]:
    counts: collections.Counter = collections.Counter()
    end = time.monotonic() + seconds
    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)
    async with httpx.AsyncClient(base_url=url, timeout=60, limits=limits) as c:

        async def loop() -> None:
            while time.monotonic() < end:
                try:
                    r = await c.get("/sql", params={"q": query, "format": "json"})
                    counts[str(r.status_code)] += 1
                except httpx.HTTPError as exc:
                    counts[type(exc).__name__] += 1

        await asyncio.gather(*(loop() for _ in range(clients)))
    return dict(counts)


if __name__ == "__main__":
    url, clients, seconds, query = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), sys.argv[4]
    print(json.dumps(asyncio.run(main(url, clients, seconds, query))))
