"""Sessions remember a pruned recording: when retention deleted the MCAP file and why.

``recording`` keeps the path the file had, so the review page and the export can say
"recording pruned" instead of "missing".

Revision ID: 0002
Revises: 0001
Create Date: 2027-01-10
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0002"
down_revision: str | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("sessions") as batch:
        batch.add_column(
            sa.Column("recording_pruned_at", sa.DateTime(timezone=True), nullable=True)
        )
        batch.add_column(sa.Column("recording_pruned", sa.String(length=255), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("sessions") as batch:
        batch.drop_column("recording_pruned")
        batch.drop_column("recording_pruned_at")
