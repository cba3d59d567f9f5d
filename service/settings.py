"""Service settings: one ``Settings`` class, environment prefix ``EQUIGQ_``, validated at start-up.

Every value has a default that runs on a laptop; production overrides via environment variables
(``EQUIGQ_API_KEYS=key1,key2``, ``EQUIGQ_SESSION_TTL_S=300`` ...). Tests build ``Settings(...)``
directly and pass it to ``create_app``; everything else calls the cached ``get_settings()``.
"""
from __future__ import annotations

import functools
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

__all__ = ["Settings", "get_settings"]


class Settings(BaseSettings):
    """Validated service configuration (see ``service/README.md`` for the table)."""

    model_config = SettingsConfigDict(env_prefix="EQUIGQ_", extra="ignore", frozen=True)

    # --- model -------------------------------------------------------------------------------
    weights: Path | None = Field(None, description="checkpoint to serve; None = shipped default weights, "
                                                    "or a seeded random-init model when none ship")
    model_name: str = Field("equigqnet", description="model config name used when no checkpoint is loaded")
    seed: int = Field(0, description="seed of the random-init model (reproducible scores in tests)")
    random_init: bool = Field(False, description="serve a seeded random-init model even where weights ship: "
                              "the planner-only baseline (its scores are noise)")
    torch_threads: int | None = Field(None, ge=1, le=256, description="intra-op threads of the inference worker; None = torch default")
    warmup: bool = Field(True, description="run one encode + score before reporting ready (first-call latency)")
    precision: Literal["auto", "fp32", "bf16"] = Field(
        "auto", description="scoring precision: fp32 / bf16 as given; auto = bf16 only on a CPU with native bf16 "
        "where a start-up probe finds it >= 1.2x faster and its scores within 0.05 of fp32's (service/precision.py)")

    # --- sessions ----------------------------------------------------------------------------
    session_ttl_s: float = Field(600.0, gt=0, description="idle time after which a session expires")
    session_budget_mb: float = Field(1024.0, gt=0, description="measured bytes sessions hold (crops, features, "
                                     "scene cloud + labels, overhead) before LRU eviction")
    session_store: str | None = Field(None, description="where sessions live: unset = this process (LRU + TTL); "
                                      "redis://host:port/db = a Redis shared by every replica (pip install '.[scale]')")
    session_cache_mb: float = Field(64.0, gt=0, description="Redis store only: decoded sessions each replica keeps "
                                    "locally (LRU by measured bytes) so repeated /score calls do not refetch them")
    session_store_timeout_s: float = Field(0.5, gt=0, le=30, description="Redis store only: connect/read timeout of "
                                           "one store call; beyond -> 503 store_unavailable")
    trim_slack_mb: float = Field(16.0, ge=0, description="RSS growth since the last malloc_trim that triggers "
                                 "the next one (glibc; also after sessions are freed)")

    # --- inference worker --------------------------------------------------------------------
    queue_size: int = Field(64, ge=1, le=100_000, description="jobs queued or running on the worker; beyond -> 503")
    max_batch_poses: int = Field(20_000, ge=1, description="poses fused into one forward pass across /score requests")
    batch_window_ms: float = Field(0.0, ge=0, le=1000, description="wait this long for more /score jobs before a "
                                   "pass; 0 = fuse only what is already queued (under load jobs pile up anyway)")
    queue_timeout_s: float = Field(30.0, gt=0, description="longest a job may wait in the queue before 503 "
                                   "(a job that has started always runs to the end)")
    retry_after_s: float = Field(1.0, gt=0, description="Retry-After sent with 503 answers")
    job_time_budget_s: float = Field(120.0, gt=0, description="longest one encode/plan job may hold the inference "
                                     "worker; CEM stops at its next iteration, rank at its next chunk (504)")

    # --- connections (service/server.py) ---------------------------------------------------------
    header_timeout_s: float = Field(10.0, gt=0, description="from a request's first byte (or the connection's "
                                    "opening) to the end of its headers; then 408 and close")
    body_timeout_s: float = Field(60.0, gt=0, description="from the end of the headers to the end of the body; "
                                  "then 408 and close")
    keepalive_timeout_s: float = Field(5.0, gt=0, description="idle time of a keep-alive connection before close")
    max_connections: int = Field(512, ge=1, description="open connections; beyond, a new one gets 503 and is closed")

    # --- request limits ----------------------------------------------------------------------
    max_points: int = Field(200_000, ge=16, description="points per uploaded cloud")
    max_poses: int = Field(20_000, ge=10_000, description="poses per /score or rank request (the card asks >= 10,000)")
    max_crops: int = Field(32, ge=1, le=1024, description="crops per session")
    max_body_mb: float = Field(64.0, gt=0, description="request body limit, counted while streaming")
    max_cem_evaluations: int = Field(200_000, ge=1, description="CEM iterations x samples x crops per /plan")

    # --- security / ops ----------------------------------------------------------------------
    api_keys: Annotated[tuple[SecretStr, ...], NoDecode] = Field(
        (), description="accepted X-API-Key values (comma-separated in the env); empty = auth off")
    view_token_ttl_s: float = Field(300.0, gt=0, le=86_400, description="lifetime of a session-viewer token "
                                    "(POST /sessions/{id}/view-token)")
    log_level: Literal["debug", "info", "warning", "error"] = "info"
    shutdown_grace_s: float = Field(30.0, ge=0, description="time in-flight requests get to finish on SIGTERM")

    @field_validator("api_keys", mode="before")
    @classmethod
    def _split_keys(cls, v: Any) -> Any:
        if isinstance(v, str):
            v = [k.strip() for k in v.split(",")]
            v = [k for k in v if k]
        return v

    @field_validator("api_keys")
    @classmethod
    def _keys_not_trivial(cls, v: tuple[SecretStr, ...]) -> tuple[SecretStr, ...]:
        for k in v:
            if len(k.get_secret_value()) < 8:
                raise ValueError("each API key needs at least 8 characters")
        return v

    @field_validator("session_store", mode="before")
    @classmethod
    def _store_url(cls, v: Any) -> Any:
        if v is None or (isinstance(v, str) and not v.strip()):
            return None  # EQUIGQ_SESSION_STORE= (empty) means the default, as unset does
        if not isinstance(v, str):
            return v
        from urllib.parse import urlsplit

        v = v.strip()
        u = urlsplit(v)
        if u.scheme not in ("redis", "rediss", "unix"):
            raise ValueError(f"session_store: expected redis://host:port/db (or rediss://, unix://), got scheme "
                             f"{u.scheme or 'none'!r}")
        try:
            u.port  # urlsplit checks the port only when asked
        except ValueError:
            raise ValueError("session_store: the port is not a number in 1..65535") from None
        if u.scheme != "unix" and not u.hostname:
            raise ValueError("session_store: no host in the URL (redis://host:port/db)")
        db = u.path.strip("/")
        if u.scheme != "unix" and db and not (db.isdigit() and int(db) < 16_384):
            raise ValueError(f"session_store: the database {db!r} must be a number (redis://host:port/0)")
        import importlib.util

        if importlib.util.find_spec("redis") is None:
            raise ValueError("session_store: a Redis store needs the 'redis' package: pip install '.[scale]'")
        return v

    @field_validator("precision", mode="before")
    @classmethod
    def _precision_case(cls, v: Any) -> Any:
        return v.strip().lower() if isinstance(v, str) else v  # EQUIGQ_PRECISION=BF16 means bf16

    @field_validator("weights")
    @classmethod
    def _weights_exist(cls, v: Path | None) -> Path | None:
        if v is not None and not v.is_file():
            raise ValueError(f"no checkpoint file at {v}")
        if v is not None and v.suffix not in (".pt", ".pth"):
            raise ValueError(f"checkpoint {v} must end in .pt or .pth")
        return v

    @property
    def auth_enabled(self) -> bool:
        return bool(self.api_keys)

    @property
    def max_body_bytes(self) -> int:
        return int(self.max_body_mb * 2**20)

    @property
    def session_budget_bytes(self) -> int:
        return int(self.session_budget_mb * 2**20)

    def public_dict(self) -> dict[str, Any]:
        """All settings with secrets masked (for the start-up log and ``equigq serve``)."""
        d = self.model_dump(mode="json")
        d["api_keys"] = ["***"] * len(self.api_keys)
        if self.session_store:  # a password may sit in the URL
            from urllib.parse import urlsplit

            u = urlsplit(self.session_store)
            if u.password:
                d["session_store"] = self.session_store.replace(f":{u.password}@", ":***@")
        return d


@functools.lru_cache(maxsize=1)
def get_settings() -> Settings:
    """Settings from the environment, read once per process."""
    return Settings()
