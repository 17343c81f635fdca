"""The configured artifact store (IRC_STORE): the folder (`local`, the embedded default) or the
service's PostgreSQL database (`postgres`), for the API, the workers and the CLI alike."""

from __future__ import annotations

from app.core.settings import Settings
from app.db.session import engine_for
from app.storage.store import LocalStore, PostgresStore, Store


def open_store(settings: Settings) -> Store:
    if settings.store == "postgres":
        return PostgresStore(
            engine_for(settings.resolved_database_url), settings.resolved_store_cache_dir, settings.store_cache_bytes
        )
    return LocalStore(settings.resolved_artifact_dir)
