"""Readiness: are the database and the broker reachable (each check says "ok" or why not)."""

from __future__ import annotations

from celery import Celery
from sqlalchemy import text
from sqlalchemy.orm import Session, sessionmaker


def check_database(sessions: sessionmaker[Session]) -> str:
    try:
        with sessions() as session:
            session.execute(text("SELECT 1"))
        return "ok"
    except Exception as e:
        return f"unreachable: {type(e).__name__}"


def check_broker(celery: Celery) -> str:
    try:
        with celery.connection_for_write() as conn:
            conn.ensure_connection(max_retries=1, timeout=2)
        return "ok"
    except Exception as e:
        return f"unreachable: {type(e).__name__}"
