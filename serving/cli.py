"""``drivecast serve``: the prediction API on uvicorn (serving/app.py).

A model that cannot be served (unknown, or a recipe whose smoothing reads the future) stops the
command with one line and exit status 2 before the server starts; ``champion`` with no alias
yet starts a server that is not ready (``/readyz`` 503) until a model is promoted.
"""

from __future__ import annotations

import argparse
import logging
import os
import socket

from drivecast.errors import UsageError

TOKEN_VARIABLE = "DRIVECAST_TOKEN"


def configure(parser: argparse.ArgumentParser) -> None:
    from training.cli import models_flag

    parser.add_argument("--store", default=None, help="feature store (default data/store)")
    models_flag(parser)
    parser.add_argument(
        "--model", action="append", default=None, metavar="NAME[:VERSION]|champion",
        help="what to serve (repeat to serve several); default champion, which follows the "
        "registry's alias and reloads when it changes",
    )  # fmt: skip
    parser.add_argument("--host", default=None, help="address to listen on (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=None, help="port (default 8000)")
    parser.add_argument(
        "--reload-interval", dest="reload_interval_s", type=float, default=None,
        help="seconds between checks of the champion alias (default 2)",
    )  # fmt: skip
    parser.add_argument("--max-sessions", type=int, default=None,
                        help="open sessions at most (default 10000)")  # fmt: skip
    parser.add_argument(
        "--session-ttl", dest="session_ttl_s", type=float, default=None,
        help="seconds an idle session lives (default 300)",
    )  # fmt: skip
    parser.add_argument(
        "--access-log", action="store_true",
        help="log every request (off by default: at a simulator's request rate it costs CPU)",
    )  # fmt: skip
    parser.add_argument(
        "--loop", choices=("auto", "uvloop", "asyncio"), default=None,
        help="event loop (default auto: uvloop where installed, else asyncio)",
    )  # fmt: skip
    parser.add_argument(
        "--http", choices=("auto", "httptools", "h11"), default=None,
        help="HTTP parser (default auto: httptools where installed, else h11)",
    )  # fmt: skip
    parser.add_argument(
        "--preview-width", type=int, default=None,
        help="preview width of the store's ETL, for models on previews (default: the ledger's)",
    )  # fmt: skip
    parser.add_argument(
        "--max-sessions-per-client", dest="max_sessions_per_client", type=int, default=None,
        help="open sessions of one client address (default: a quarter of --max-sessions)",
    )  # fmt: skip
    parser.add_argument(
        "--allowed-hosts", action="append", default=None, metavar="NAME[,NAME]",
        help="Host names to answer besides localhost and the bind address, e.g. the machine's "
        "name behind --host 0.0.0.0 ('*': any; repeat or comma-separate; default: none)",
    )  # fmt: skip
    parser.add_argument(
        "--token", default=None,
        help="require 'Authorization: Bearer TOKEN' on every request but /healthz (default: "
        f"${TOKEN_VARIABLE}, better than this flag, which process lists show; unset: none)",
    )  # fmt: skip
    parser.add_argument(
        "--no-sql", dest="sql", action="store_false", default=None,
        help="turn off the browser view and /sql (the API only)",
    )  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from serving.settings import Settings

    names = ("store", "models_dir", "host", "port", "reload_interval_s", "max_sessions",
             "session_ttl_s", "preview_width", "loop", "http", "max_sessions_per_client",
             "sql")  # fmt: skip
    overrides = {k: getattr(args, k) for k in names}
    overrides["models"] = tuple(args.model) if args.model else None
    if args.allowed_hosts:
        overrides["allowed_hosts"] = tuple(
            h.strip() for arg in args.allowed_hosts for h in arg.split(",") if h.strip()
        )
    overrides["token"] = args.token or os.environ.get(TOKEN_VARIABLE) or None
    try:
        settings = Settings.from_env(**overrides)
    except (ValidationError, ValueError) as exc:
        raise UsageError(_first_line(exc)) from None
    from feature_store.fsio import store_problem
    from training.registry import registry_problem

    problem = store_problem(settings.store, local_only=True) or _port_problem(settings)
    if problem:
        raise UsageError(problem)
    problem = registry_problem(settings.models_dir)
    if problem:
        raise UsageError(problem)
    # Before torch (and LightGBM) load OpenMP: a request runs on a pool thread, and OpenMP's
    # default team per thread (all cores, spin-waiting) made a 2 ms forward take 5-11 ms there.
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, str(settings.torch_threads))
    import uvicorn

    from serving import protocols
    from serving.app import build_state, create_app
    from training.registry import NotRegistered
    from training.servable import NotServable

    try:
        state = build_state(settings)
        state.models.load_all(strict=True)
    except (NotServable, NotRegistered, ValueError) as exc:
        raise UsageError(exc) from None
    log = logging.getLogger("drivecast.serve")
    log.setLevel(logging.INFO)  # loads and swaps
    app = create_app(settings, state)
    fast = settings.uvicorn_options()
    log.info("uvicorn on the %s loop, the %s HTTP parser", fast["loop"], fast["http"])
    options = {**fast, **protocols.uvicorn_options(fast["http"])}
    uvicorn.run(app, host=settings.host, port=settings.port, log_level="info",
                access_log=args.access_log, **options)  # fmt: skip
    return 0


def _port_problem(settings) -> str | None:
    """Why the server cannot listen on its host and port (one line), or None: asked before
    uvicorn, whose own refusal is a logged ``[Errno 98]`` and exit 3. Bound as uvicorn binds
    (``SO_REUSEADDR``), so a port only in TIME_WAIT is not refused."""
    if not settings.port:
        return None  # any free port
    family = socket.AF_INET6 if ":" in settings.host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((settings.host, settings.port))
        except OSError as exc:
            return (f"cannot listen on {settings.host} port {settings.port}: "
                    f"{exc.strerror or exc} (another server? pick one with --port)")  # fmt: skip
    return None


def _first_line(exc: Exception) -> str:
    from pydantic import ValidationError

    if isinstance(exc, ValidationError):
        e = exc.errors()[0]
        return f"{'.'.join(map(str, e['loc']))}: {e['msg']}"
    return str(exc)
