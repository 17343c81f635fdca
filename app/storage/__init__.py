"""The artifact store (store: the Store interface, LocalStore and PostgresStore) and its keys
(keys), shared by the API and the worker."""

from app.storage.store import LocalStore, PostgresStore, Store

__all__ = ["LocalStore", "PostgresStore", "Store"]
