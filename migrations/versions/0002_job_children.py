"""jobs.parent_id: a job's children (the members of an ensemble training)

Revision ID: 0002
Revises: 0001
Create Date: 2027-01-20
"""
import datetime as dt

from alembic import op
import sqlalchemy as sa


revision = '0002'
down_revision = '0001'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('jobs', schema=None) as batch_op:
        batch_op.add_column(sa.Column('parent_id', sa.String(length=32), nullable=True))
        batch_op.create_index(batch_op.f('ix_jobs_parent_id'), ['parent_id'], unique=False)
        batch_op.create_foreign_key('fk_jobs_parent_id_jobs', 'jobs', ['parent_id'], ['id'])


def downgrade() -> None:
    # The rows stay. A service without children would neither run a child nor join its parent, so
    # the families still in flight end here as failed (their reserved versions then settle as
    # failed too), and the children, invisible without the column, keep their kind `train-member`.
    jobs = sa.table('jobs', sa.column('id', sa.String), sa.column('parent_id', sa.String),
                    sa.column('status', sa.String), sa.column('error', sa.JSON),
                    sa.column('finished_at', sa.DateTime), sa.column('updated_at', sa.DateTime),
                    sa.column('lease_owner', sa.String), sa.column('lease_expires_at', sa.DateTime))
    family = sa.or_(jobs.c.parent_id.is_not(None),
                    jobs.c.id.in_(sa.select(jobs.c.parent_id).where(jobs.c.parent_id.is_not(None))
                                  .scalar_subquery()))
    now = dt.datetime.now(dt.timezone.utc).replace(tzinfo=None)
    op.execute(jobs.update().where(family, jobs.c.status.in_(('queued', 'running'))).values(
        status='failed', finished_at=now, updated_at=now, lease_owner=None, lease_expires_at=None,
        error={"title": "Downgraded", "detail": "the database was downgraded below revision 0002 (job "
               "children) while this job's family was in flight"}))
    with op.batch_alter_table('jobs', schema=None) as batch_op:
        batch_op.drop_constraint('fk_jobs_parent_id_jobs', type_='foreignkey')
        batch_op.drop_index(batch_op.f('ix_jobs_parent_id'))
        batch_op.drop_column('parent_id')
