"""The server's one typed configuration: from ``DRIVECAST_SERVE_*`` variables plus overrides.

``drivecast serve`` builds it from its flags; ``create_app(Settings(...))`` takes it directly
(tests). Unknown keys are errors, as in every config of the project (drivecast/config.py).
"""

from __future__ import annotations

import importlib.util
import json
import os
from typing import Any, Literal

from pydantic import Field, SecretStr, ValidationInfo, field_validator

from drivecast.config import StrictConfig
from feature_store.fsio import cache_root
from training.registry import CHAMPION, RegistryRoot

ENV_PREFIX = "DRIVECAST_SERVE_"


class Settings(StrictConfig):
    """Everything ``drivecast serve`` needs; sizes in bytes, times in seconds."""

    store: str = Field("data/store", description="the feature store (for the ETL's settings)")
    models_dir: RegistryRoot = Field("data/models", description="the model registry")
    models: tuple[str, ...] = Field(
        (CHAMPION,), description="what to serve: NAME, NAME:VERSION or champion (the alias)"
    )
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    reload_interval_s: float = Field(
        2.0, gt=0, description="how often the champion alias is checked for a change"
    )
    max_body_bytes: int = Field(8 << 20, ge=1024, description="JSON request bodies")
    max_frames_bytes: int = Field(
        128 << 20, ge=1024, description="TFRecord bodies of :predict_frames (a real frame ~5 MB)"
    )
    max_instances: int = Field(4096, ge=1, description="instances in one :predict request")
    max_sessions: int = Field(10_000, ge=1, description="open sessions at once")
    max_sessions_per_client: int | None = Field(
        None, ge=1, description="open sessions of one client address; None: max_sessions / 4"
    )
    session_ttl_s: float = Field(300.0, gt=0, description="a session idle this long expires")
    loop: Literal["auto", "uvloop", "asyncio"] = Field(
        "auto", description="uvicorn's event loop; auto: uvloop where installed, else asyncio"
    )
    http: Literal["auto", "httptools", "h11"] = Field(
        "auto", description="uvicorn's HTTP parser; auto: httptools where installed, else h11"
    )
    torch_threads: int = Field(
        1, ge=1, description="torch CPU threads per forward (requests run on a thread pool)"
    )
    tolerance_m: float | None = Field(
        None, ge=0, description="front-car tolerance of :predict_frames; None: the store's ETL"
    )
    preview_width: int | None = Field(
        None, ge=16, description="preview width for preview-embedded models; None: the store's"
    )
    # The browser view (serving/routes/pages.py, serving/routes/sql.py).
    cache_dir: str | None = Field(
        None,
        validate_default=True,
        description="where the pages' videos are cached; None: $XDG_CACHE_HOME/drivecast "
        "(~/.cache/drivecast); never inside the store",
    )
    sql_max_rows: int = Field(2000, ge=1, le=100_000, description="rows of one /sql answer")
    sql_timeout_s: float = Field(10.0, gt=0, description="a /sql query is stopped after this")
    # Who may call, and what (serving/security.py, serving/sql_pool.py).
    sql: bool = Field(True, description="the browser view and /sql; False: the API only")
    sql_max_bytes: int = Field(
        16 << 20, ge=4096, description="bytes of one /sql answer (the rows that fit, saying so)"
    )
    sql_memory_bytes: int = Field(
        2 << 30, ge=128 << 20, description="memory one /sql query may take (in its own process)"
    )
    sql_workers: int = Field(2, ge=1, le=16, description="/sql queries running at once")
    sql_queue: int = Field(8, ge=0, description="/sql queries waiting for one; beyond, 503")
    allowed_hosts: tuple[str, ...] = Field(
        (), description="Host names answered besides localhost and the bind address ('*': any)"
    )
    token: SecretStr | None = Field(
        None, description="a bearer token every request but /healthz must carry"
    )

    @field_validator("models")
    @classmethod
    def _some_model(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        if not v:
            raise ValueError("serve at least one model")
        return v

    @field_validator("loop", "http")
    @classmethod
    def _installed(cls, v: str) -> str:
        if v not in ("auto", "asyncio", "h11") and importlib.util.find_spec(v) is None:
            raise ValueError(f"{v} is not installed (pip install {v}, or leave it at auto)")
        return v

    @field_validator("cache_dir")
    @classmethod
    def _cache_outside_store(cls, v: str | None, info: ValidationInfo) -> str | None:
        store = os.path.realpath(info.data.get("store", cls.model_fields["store"].default))
        if os.path.commonpath([store, os.path.realpath(_cache_root(v))]) == store:
            raise ValueError(f"{_cache_root(v)!r} is inside the store {store!r}")
        return v

    def uvicorn_options(self) -> dict[str, str]:
        """uvicorn's ``loop`` and ``http``: the fast C implementations (uvloop, httptools) where
        installed and not turned off, else asyncio and h11. Named, not left to uvicorn's own
        "auto", so the server can say which it runs on."""
        return {"loop": _pick(self.loop, "uvloop", "asyncio"),
                "http": _pick(self.http, "httptools", "h11")}  # fmt: skip

    @property
    def cache_root(self) -> str:
        """The folder of the pages' caches: ``cache_dir``, else the user's cache folder."""
        return _cache_root(self.cache_dir)

    @classmethod
    def from_env(cls, environ: dict[str, str] | None = None, **overrides: Any) -> Settings:
        """Settings from ``DRIVECAST_SERVE_<FIELD>`` variables (lists comma-separated),
        then ``overrides`` (None values are skipped); unknown variables are errors."""
        env = os.environ if environ is None else environ
        data: dict[str, Any] = {}
        for key, value in env.items():
            if not key.startswith(ENV_PREFIX):
                continue
            name = key[len(ENV_PREFIX) :].lower()
            if name not in cls.model_fields:
                raise ValueError(f"{key}: no such setting; known: {sorted(cls.model_fields)}")
            data[name] = value.split(",") if name in _LISTS else _env_value(value)
        data.update({k: v for k, v in overrides.items() if v is not None})
        return cls.model_validate(data)


_LISTS = ("models", "allowed_hosts")  # comma-separated in the environment


def _pick(choice: str, fast: str, fallback: str) -> str:
    if choice != "auto":
        return choice
    return fast if importlib.util.find_spec(fast) is not None else fallback


def _cache_root(cache_dir: str | None) -> str:
    return cache_dir if cache_dir is not None else cache_root()


def _env_value(text: str) -> Any:
    """A number or JSON literal as such, anything else as the string it is."""
    try:
        return json.loads(text)
    except ValueError:
        return text
