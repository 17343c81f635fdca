"""The artifact store (store: LocalStore) and its keys (keys), shared by the API and the worker."""

from app.storage.store import LocalStore

__all__ = ["LocalStore"]
