"""Queries scoped by the caller's lab: another lab's rows are invisible (their ids answer 404), and
soft-deleted rows are gone."""

from __future__ import annotations

import datetime as dt

from sqlalchemy import Select, func, select, update
from sqlalchemy.orm import Session

from app.core.ids import is_id
from app.core.problems import not_found
from app.db.orm import Dataset, Job


class Datasets:
    def __init__(self, session: Session, lab_id: str):
        self.session, self.lab_id = session, lab_id

    def _live(self) -> Select[Dataset]:
        return select(Dataset).where(Dataset.lab_id == self.lab_id, Dataset.deleted_at.is_(None))

    def get(self, dataset_id: str) -> Dataset:
        if not is_id(dataset_id):  # not one of our ids: unknown, before it reaches a query
            raise not_found("dataset")
        row = self.session.scalar(self._live().where(Dataset.id == dataset_id))
        if row is None:
            raise not_found("dataset")
        return row

    def by_content(self, content_hash: str) -> Dataset | None:
        return self.session.scalar(self._live().where(Dataset.content_hash == content_hash))

    def page(self, limit: int, offset: int) -> tuple[list[Dataset], int]:
        total = self.session.scalar(select(func.count()).select_from(self._live().subquery()))
        rows = self.session.scalars(
            self._live().order_by(Dataset.created_at.desc(), Dataset.id).limit(limit).offset(offset)
        ).all()
        return list(rows), int(total or 0)

    def unfinished_jobs(self, dataset: Dataset, terminal: tuple[str, ...]) -> list[Job]:
        """The dataset's jobs of every kind (fits, group fits, checks, beliefs, designs) not yet in
        one of the `terminal` states; a job's children come with it (cancel reaches them)."""
        q = select(Job).where(
            Job.lab_id == self.lab_id,
            Job.dataset_id == dataset.id,
            Job.parent_id.is_(None),
            Job.status.not_in(terminal),
        )
        return list(self.session.scalars(q.order_by(Job.created_at, Job.id)))

    def soft_delete(self, dataset: Dataset, now: dt.datetime) -> None:
        """The dataset and every job of it soft-deleted, in the session's transaction."""
        self.session.execute(
            update(Job).where(Job.dataset_id == dataset.id, Job.lab_id == self.lab_id).values(deleted_at=now)
        )
        self.session.execute(update(Dataset).where(Dataset.id == dataset.id).values(deleted_at=now))


# What a 404 calls a job of a kind whose name is not a word.
NOUNS = {"crossval": "cross-validation", "group-fit": "group fit"}


class Jobs:
    """Jobs of one kind ("fit", "train", …) of the lab: the resources, never a job's children (their
    parent shows them in its progress)."""

    def __init__(self, session: Session, lab_id: str, kind: str):
        self.session, self.lab_id, self.kind = session, lab_id, kind
        self.noun = NOUNS.get(kind, kind)

    def _live(self) -> Select[Job]:
        return select(Job).where(
            Job.lab_id == self.lab_id, Job.kind == self.kind, Job.deleted_at.is_(None), Job.parent_id.is_(None)
        )

    def get(self, job_id: str) -> Job:
        if not is_id(job_id):
            raise not_found(self.noun)
        row = self.session.scalar(self._live().where(Job.id == job_id))
        if row is None:
            raise not_found(self.noun)
        return row

    def page(
        self, limit: int, offset: int, dataset: str | None = None, status: str | None = None
    ) -> tuple[list[Job], int]:
        q = self._live()
        if dataset is not None:
            q = q.where(Job.dataset_id == dataset)
        if status is not None:
            q = q.where(Job.status == status)
        total = self.session.scalar(select(func.count()).select_from(q.subquery()))
        rows = self.session.scalars(q.order_by(Job.created_at.desc(), Job.id).limit(limit).offset(offset)).all()
        return list(rows), int(total or 0)

    def of_dataset(self, dataset_id: str) -> list[Job]:
        """Every live job of the dataset (a dataset has few: one per fit asked for)."""
        return self.page(10_000, 0, dataset=dataset_id)[0]

    def in_group(self, group: str) -> list[Job]:
        """The fits of one per-subject request (options.group), oldest first."""
        return list(
            self.session.scalars(
                self._live().where(Job.options["group"].as_string() == group).order_by(Job.created_at, Job.id)
            )
        )
