"""owners of scans and exemplars (who may delete them besides an admin)

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-16 19:40:00
"""
import sqlalchemy as sa
from alembic import op

revision = '0003'
down_revision = '0002'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('face_scans', schema=None) as batch_op:
        batch_op.add_column(sa.Column('owner_token_id', sa.String(length=32), nullable=True))
    with op.batch_alter_table('exemplars', schema=None) as batch_op:
        batch_op.add_column(sa.Column('owner_token_id', sa.String(length=32), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table('exemplars', schema=None) as batch_op:
        batch_op.drop_column('owner_token_id')
    with op.batch_alter_table('face_scans', schema=None) as batch_op:
        batch_op.drop_column('owner_token_id')
