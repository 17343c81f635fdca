"""The database: the ORM (orm), engines and sessions (session), queries scoped by the caller's lab
(repositories) and the Alembic migrations' glue (migrate)."""
