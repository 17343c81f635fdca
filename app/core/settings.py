"""One settings class for the app, the worker and the CLI (environment variables prefixed IRC_)."""

from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

# The longest grace a rotation may give the old key: beyond a month it is no longer a switch-over.
MAX_KEY_ROTATION_GRACE_SECONDS = 30 * 24 * 3600


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="IRC_", extra="ignore")

    # Embedded default: everything lives under `home` (SQLite, the filesystem broker, artifacts).
    home: Path = Path("var")
    database_url: str | None = None  # default sqlite:///<home>/irc.db; production: postgresql+psycopg://…
    broker_url: str | None = None  # default kombu's filesystem transport under <home>/broker; production: redis://…
    artifact_dir: Path | None = None  # default <home>/artifacts
    # Where artifacts live (app/storage/store.py): `local`, the artifact folder (shared between hosts
    # only as a shared folder); `postgres`, the service's PostgreSQL database, so that the API and
    # workers on different hosts need only the database and the broker. The postgres store keeps
    # the files code needs as files (bundles to load, checkpoints) in a cache folder per host.
    store: Literal["local", "postgres"] = "local"
    store_cache_dir: Path | None = None  # default <home>/store-cache
    store_cache_bytes: int = Field(4 * 2**30, ge=0)  # beyond it the least recently used copies go

    host: str = "127.0.0.1"
    port: int = 8000

    max_upload_bytes: int = Field(64 * 2**20, gt=0)  # answered with 413 while streaming
    max_request_bytes: int = Field(1 * 2**20, gt=0)  # any other request body
    max_upload_rows: int = Field(2_000_000, gt=0)
    rate_limit_per_minute: int = Field(600, gt=0)  # per API key (keyless: per client IP), per API process
    rate_limit_burst: int = Field(100, gt=0)
    # A rotated key stays valid this long beside its replacement, so a lab can switch every script
    # and notebook without an outage; a day covers a lab that reads its mail once a day
    # (docs/operations/keys.md). A leaked key is revoked, not rotated. `irc keys rotate --grace`
    # and the admin route's grace_seconds override it per rotation, within the same bounds.
    key_rotation_grace_seconds: int = Field(24 * 3600, ge=0, le=MAX_KEY_ROTATION_GRACE_SECONDS)
    # Uploads are read and checked (CPU-bound, holding the GIL) in this many processes per API
    # process, so that the API's other requests do not queue behind them; 0 checks them inline, in
    # the request's thread (as a notebook would). At `ingest_nice` lower CPU priority than the API.
    ingest_processes: int = Field(1, ge=0, le=64)
    ingest_nice: int = Field(5, ge=0, le=19)
    page_size: int = 50
    max_page_size: int = 200

    # Jobs: the database row is the truth; the lease says who runs it and until when.
    lease_seconds: float = Field(60.0, gt=0)
    heartbeat_seconds: float = Field(10.0, gt=0)
    max_attempts: int = Field(3, ge=1)
    reaper_interval_seconds: float = Field(15.0, gt=0)
    requeue_after_seconds: float = Field(120.0, gt=0)  # a queued job nobody claimed gets its doorbell rung again
    orphan_sweep_seconds: float = Field(600.0, gt=0)  # how often the reaper looks for orphan artifacts
    orphan_age_seconds: float = Field(3600.0, ge=0)  # older than any upload in flight
    # Quotas per lab (app/services/quotas.py, docs/operations/quotas.md); an admin overrides them
    # per lab (PUT /v1/admin/labs/{lab}/quotas). Active: the lab's queued + running jobs (a
    # per-subject request of 100 subjects is 100); over it a submission gets 429. Running: the jobs
    # of the lab holding a worker while another lab's work waits (the fair share). Stored: bytes
    # of the lab's datasets and fits in the artifact store; an upload past it gets 507.
    quota_active_jobs: int = Field(200, ge=0)
    quota_running_jobs: int = Field(4, ge=0)
    quota_stored_bytes: int = Field(20 * 2**30, ge=0)
    quota_retry_after_seconds: int = Field(60, ge=1)  # the Retry-After of a 429 over the active-jobs quota
    fit_soft_time_limit_s: int = 6 * 3600
    train_soft_time_limit_s: int = 48 * 3600
    # The particle filter's particles per trial for a fit's belief table (app/services/beliefs.py):
    # the posterior draws each step's belief and its spread are averaged over.
    beliefs_particles: int = Field(128, ge=2, le=4096)
    # The same for a fit's experiment design (app/services/design.py): the filters' particles per
    # simulated trial when the information of each candidate trial type is estimated.
    design_particles: int = Field(128, ge=2, le=4096)
    # The most cells (subjects, or subject × condition pairs) one group fit may queue: each is a fit
    # of its own (app/services/group_fits.py).
    group_max_cells: int = Field(200, ge=2)
    # Per worker process; None: the machine's cores shared among its worker_concurrency processes. A
    # fit spreads its filters' shards and gradients' chunks over them (models.runtime.parallel): on a 2-core
    # machine a 500-trial fit took 391–741 s on two threads, 10–29 minutes on one beside another fit.
    torch_threads: int | None = Field(None, ge=1)
    worker_concurrency: int = Field(1, ge=1)
    # Fits and trainings are batch work: run them at lower CPU priority so that an API sharing the
    # machine (the embedded mode, or a small deployment) keeps answering quickly.
    worker_nice: int = Field(10, ge=0, le=19)
    worker_max_memory_mb: int = Field(8192, gt=0)  # a child above this is replaced after its task

    @model_validator(mode="after")
    def _store_needs_postgresql(self) -> Settings:
        if self.store == "postgres" and not self.resolved_database_url.startswith("postgresql"):
            raise ValueError(
                "IRC_STORE=postgres keeps the artifacts in the database and needs PostgreSQL: set "
                "IRC_DATABASE_URL=postgresql+psycopg://… (or IRC_STORE=local)"
            )
        return self

    @property
    def resolved_torch_threads(self) -> int:
        if self.torch_threads is not None:
            return self.torch_threads
        return max(1, len(os.sched_getaffinity(0)) // self.worker_concurrency)

    @property
    def resolved_database_url(self) -> str:
        return self.database_url or f"sqlite:///{(self.home / 'irc.db').resolve()}"

    @property
    def resolved_broker_url(self) -> str:
        return self.broker_url or "filesystem://"

    @property
    def broker_folder(self) -> Path:
        return (self.home / "broker").resolve()

    @property
    def resolved_artifact_dir(self) -> Path:
        return (self.artifact_dir or self.home / "artifacts").resolve()

    @property
    def resolved_store_cache_dir(self) -> Path:
        return (self.store_cache_dir or self.home / "store-cache").resolve()

    @property
    def embedded(self) -> bool:
        return self.resolved_broker_url.startswith("filesystem")


@lru_cache
def get_settings() -> Settings:
    return Settings()
