"""The monitor's life cycle: versions, promotions, background jobs, and false-alarm labels.

- ``monitor_versions``: every checkpoint the cell can run (its SHA-256, parent, kind, what it
  was fitted or calibrated on, its figures); ``monitor_promotions``: which one runs, since when;
  ``jobs``: recalibrate / retrain / compare with their progress and result.
- ``sessions.monitor_version_id``: the version that ran a session.
- ``labels.false_alarm``: the monitor triggered in the span and nothing needed a person.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-24
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

UTC = sa.DateTime(timezone=True)


def upgrade() -> None:
    op.create_table(
        "monitor_versions",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("sha256", sa.String(length=64), nullable=False),
        sa.Column("path", sa.String(length=1024), nullable=False),
        sa.Column("monitor", sa.String(length=64), nullable=False),
        sa.Column("parent_id", sa.Integer(), nullable=True),
        sa.Column("kind", sa.String(length=16), nullable=False),
        sa.Column("note", sa.Text(), nullable=False),
        sa.Column("data", sa.JSON(), nullable=False),
        sa.Column("metrics", sa.JSON(), nullable=False),
        sa.Column("created_by", sa.Integer(), nullable=True),
        sa.Column("created_at", UTC, nullable=False),
        sa.CheckConstraint(
            "kind IN ('shipped', 'imported', 'calibrated', 'trained')",
            name="ck_monitor_versions_kind",
        ),
        sa.ForeignKeyConstraint(
            ["created_by"],
            ["users.id"],
            name="fk_monitor_versions_created_by_users",
            ondelete="SET NULL",
        ),
        sa.ForeignKeyConstraint(
            ["parent_id"],
            ["monitor_versions.id"],
            name="fk_monitor_versions_parent_id_monitor_versions",
            ondelete="SET NULL",
        ),
        sa.PrimaryKeyConstraint("id", name="pk_monitor_versions"),
        sa.UniqueConstraint("sha256", name="uq_monitor_versions_sha256"),
    )
    op.create_table(
        "monitor_promotions",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("version_id", sa.Integer(), nullable=False),
        sa.Column("cell", sa.String(length=128), nullable=True),
        sa.Column("at", UTC, nullable=False),
        sa.Column("by", sa.Integer(), nullable=True),
        sa.Column("reason", sa.Text(), nullable=False),
        sa.Column("rollback", sa.Boolean(), nullable=False),
        sa.ForeignKeyConstraint(
            ["by"], ["users.id"], name="fk_monitor_promotions_by_users", ondelete="SET NULL"
        ),
        sa.ForeignKeyConstraint(
            ["version_id"],
            ["monitor_versions.id"],
            name="fk_monitor_promotions_version_id_monitor_versions",
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name="pk_monitor_promotions"),
    )
    op.create_index("ix_monitor_promotions_at", "monitor_promotions", ["at"])
    op.create_index("ix_monitor_promotions_version_id", "monitor_promotions", ["version_id"])
    op.create_table(
        "jobs",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("kind", sa.String(length=16), nullable=False),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("params", sa.JSON(), nullable=False),
        sa.Column("estimate", sa.JSON(), nullable=True),
        sa.Column("progress", sa.JSON(), nullable=False),
        sa.Column("result", sa.JSON(), nullable=True),
        sa.Column("error", sa.Text(), nullable=False),
        sa.Column("work_dir", sa.String(length=1024), nullable=True),
        sa.Column("pid", sa.Integer(), nullable=True),
        sa.Column("host", sa.String(length=255), nullable=True),
        sa.Column("created_by", sa.Integer(), nullable=True),
        sa.Column("created_at", UTC, nullable=False),
        sa.Column("started_at", UTC, nullable=True),
        sa.Column("ended_at", UTC, nullable=True),
        sa.CheckConstraint("kind IN ('calibrate', 'train', 'compare')", name="ck_jobs_kind"),
        sa.CheckConstraint(
            "status IN ('queued', 'running', 'done', 'failed', 'cancelled')",
            name="ck_jobs_status",
        ),
        sa.ForeignKeyConstraint(
            ["created_by"], ["users.id"], name="fk_jobs_created_by_users", ondelete="SET NULL"
        ),
        sa.PrimaryKeyConstraint("id", name="pk_jobs"),
    )
    op.create_index("ix_jobs_status", "jobs", ["status"])
    with op.batch_alter_table("sessions") as batch:
        batch.add_column(sa.Column("monitor_version_id", sa.Integer(), nullable=True))
        batch.create_index("ix_sessions_monitor_version_id", ["monitor_version_id"])
        batch.create_foreign_key(
            "fk_sessions_monitor_version_id_monitor_versions",
            "monitor_versions",
            ["monitor_version_id"],
            ["id"],
            ondelete="SET NULL",
        )
    with op.batch_alter_table("labels") as batch:
        batch.add_column(
            sa.Column("false_alarm", sa.Boolean(), nullable=False, server_default=sa.false())
        )
        batch.create_check_constraint("false_alarm_cls", "NOT false_alarm OR cls <> 'C4'")


def downgrade() -> None:
    with op.batch_alter_table("labels") as batch:
        batch.drop_constraint("false_alarm_cls", type_="check")
        batch.drop_column("false_alarm")
    with op.batch_alter_table("sessions") as batch:
        batch.drop_constraint("fk_sessions_monitor_version_id_monitor_versions", type_="foreignkey")
        batch.drop_index("ix_sessions_monitor_version_id")
        batch.drop_column("monitor_version_id")
    op.drop_index("ix_jobs_status", table_name="jobs")
    op.drop_table("jobs")
    op.drop_index("ix_monitor_promotions_version_id", table_name="monitor_promotions")
    op.drop_index("ix_monitor_promotions_at", table_name="monitor_promotions")
    op.drop_table("monitor_promotions")
    op.drop_table("monitor_versions")
