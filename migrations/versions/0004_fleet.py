"""The fleet: cell agents and the rows they upload.

- ``cells``: one row per registered cell agent (its name, the SHA-256 of its bearer token,
  when it last synced, what it said of itself).
- ``sessions.origin_id``, ``interventions.origin_id``, ``events.origin_id``: a row an agent
  uploaded keeps the agent's own id, unique per cell (sessions) or per session (the others),
  so an upload is an idempotent upsert.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-25
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0004"
down_revision: str | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

UTC = sa.DateTime(timezone=True)
ORIGIN = {
    "sessions": ("cell", "uq_sessions_cell_origin_id"),
    "interventions": ("session_id", "uq_interventions_session_id_origin_id"),
    "events": ("session_id", "uq_events_session_id_origin_id"),
}
"""Table: (the column the origin id is unique with, the constraint's name)."""


def upgrade() -> None:
    op.create_table(
        "cells",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=64), nullable=False),
        sa.Column("token_sha256", sa.String(length=64), nullable=True),
        sa.Column("created_by", sa.Integer(), nullable=True),
        sa.Column("created_at", UTC, nullable=False),
        sa.Column("last_seen_at", UTC, nullable=True),
        sa.Column("agent", sa.JSON(), nullable=False),
        sa.Column("revoked_at", UTC, nullable=True),
        sa.ForeignKeyConstraint(
            ["created_by"], ["users.id"], name="fk_cells_created_by_users", ondelete="SET NULL"
        ),
        sa.PrimaryKeyConstraint("id", name="pk_cells"),
        sa.UniqueConstraint("name", name="uq_cells_name"),
        sa.UniqueConstraint("token_sha256", name="uq_cells_token_sha256"),
    )
    for table, (scope, name) in ORIGIN.items():
        with op.batch_alter_table(table) as batch:
            batch.add_column(sa.Column("origin_id", sa.Integer(), nullable=True))
            batch.create_unique_constraint(name, [scope, "origin_id"])


def downgrade() -> None:
    for table, (_, name) in reversed(ORIGIN.items()):
        with op.batch_alter_table(table) as batch:
            batch.drop_constraint(name, type_="unique")
            batch.drop_column("origin_id")
    op.drop_table("cells")
