"""artifact_chunks: the artifact store in PostgreSQL (IRC_STORE=postgres), objects as chunks

Revision ID: 0004
Revises: 0003
Create Date: 2027-02-10
"""
from alembic import op
import sqlalchemy as sa


revision = '0004'
down_revision = '0003'
branch_labels = None
depends_on = None


def upgrade() -> None:
    # The key sorts bytewise on PostgreSQL (collation "C"): a folder's keys are one range of the
    # primary key's index, whatever the database's own collation.
    op.create_table('artifact_chunks',
    sa.Column('key', sa.String(length=512).with_variant(sa.String(length=512, collation='C'), 'postgresql'),
              nullable=False),
    sa.Column('chunk', sa.Integer(), autoincrement=False, nullable=False),
    sa.Column('data', sa.LargeBinary(), nullable=False),
    sa.Column('size', sa.BigInteger(), nullable=False),
    sa.Column('created_at', sa.DateTime(), nullable=False),
    sa.PrimaryKeyConstraint('key', 'chunk')
    )


def downgrade() -> None:
    # The objects stored in the database go with the table: with IRC_STORE=postgres, copy them out
    # first (irc backup) or they are lost. The folder store is not touched.
    op.drop_table('artifact_chunks')
