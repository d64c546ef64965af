"""one stored job spec; checkpoint bytes in their own table; superseded metrics

- ``jobs.spec``: the resolved JobSpec as one JSON document, replacing the fifteen option columns it
  was spread over (``agent``, ``env`` and ``priority`` stay as columns: the queue and the listing query
  them; they are written from the spec in one place, ``jobs/store.py``).
- ``checkpoint_blobs``: the bytes of each checkpoint, behind the checkpoint store interface
  (``jobs/checkpoint_store.py``); ``checkpoints`` keeps the metadata and the seq of its event.
- ``events.superseded``: metrics an attempt wrote after the checkpoint the next attempt resumed from.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-15
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None

OPTION_COLUMNS = {
    "env_kwargs": sa.JSON(), "hyperparameters": sa.JSON(), "seed": sa.BigInteger(),
    "total_timesteps": sa.BigInteger(), "total_episodes": sa.BigInteger(),
    "eval_every_timesteps": sa.BigInteger(), "eval_episodes": sa.Integer(), "stop_on_eval_return": sa.Float(),
    "solved_return": sa.Float(), "checkpoint_every_timesteps": sa.BigInteger(),
    "checkpoint_every_seconds": sa.Float(), "checkpoint_keep_last": sa.Integer(), "name": sa.String(200),
    "tags": sa.JSON(), "time_limit_seconds": sa.Float(),
}


def _spec(row) -> dict:
    return {
        "agent": row.agent, "env": row.env, "env_kwargs": row.env_kwargs, "hyperparameters": row.hyperparameters,
        "seed": row.seed, "total_timesteps": row.total_timesteps, "total_episodes": row.total_episodes,
        "eval": {"every_timesteps": row.eval_every_timesteps, "episodes": row.eval_episodes},
        "stop_on_eval_return": row.stop_on_eval_return,
        "checkpoint": {"every_timesteps": row.checkpoint_every_timesteps,
                       "every_seconds": row.checkpoint_every_seconds, "keep_last": row.checkpoint_keep_last},
        "name": row.name, "tags": row.tags, "priority": row.priority,
        "time_limit_seconds": row.time_limit_seconds, "solved_return": row.solved_return,
    }


def upgrade() -> None:
    bind = op.get_bind()
    with op.batch_alter_table("jobs") as batch:
        batch.add_column(sa.Column("spec", sa.JSON()))
    jobs = sa.table("jobs", sa.column("pk"), sa.column("agent"), sa.column("env"), sa.column("priority"),
                    sa.column("spec", sa.JSON()), *(sa.column(n, t) for n, t in OPTION_COLUMNS.items()))
    for row in bind.execute(sa.select(jobs)).all():
        bind.execute(jobs.update().where(jobs.c.pk == row.pk).values(spec=_spec(row)))
    with op.batch_alter_table("jobs") as batch:
        batch.alter_column("spec", existing_type=sa.JSON(), nullable=False)
        for name in OPTION_COLUMNS:
            batch.drop_column(name)

    op.create_table(
        "checkpoint_blobs",
        sa.Column("checkpoint_id", sa.String(40), primary_key=True),
        sa.Column("payload", sa.LargeBinary(), nullable=False),
    )
    op.execute("INSERT INTO checkpoint_blobs (checkpoint_id, payload) SELECT id, payload FROM checkpoints")
    with op.batch_alter_table("checkpoints") as batch:
        batch.drop_column("payload")
        batch.add_column(sa.Column("event_seq", sa.BigInteger()))

    with op.batch_alter_table("events") as batch:
        batch.add_column(sa.Column("superseded", sa.Boolean(), nullable=False, server_default=sa.false()))


def downgrade() -> None:
    with op.batch_alter_table("events") as batch:
        batch.drop_column("superseded")
    with op.batch_alter_table("checkpoints") as batch:
        batch.drop_column("event_seq")
        batch.add_column(sa.Column("payload", sa.LargeBinary()))
    op.execute("UPDATE checkpoints SET payload = (SELECT payload FROM checkpoint_blobs "
               "WHERE checkpoint_blobs.checkpoint_id = checkpoints.id)")
    op.drop_table("checkpoint_blobs")
    bind = op.get_bind()
    with op.batch_alter_table("jobs") as batch:
        for name, type_ in OPTION_COLUMNS.items():
            batch.add_column(sa.Column(name, type_))
    jobs = sa.table("jobs", sa.column("pk"), sa.column("spec", sa.JSON()),
                    *(sa.column(n, t) for n, t in OPTION_COLUMNS.items()))
    for pk, spec in bind.execute(sa.select(jobs.c.pk, jobs.c.spec)).all():
        flat = {**{k: spec.get(k) for k in OPTION_COLUMNS if k in spec},
                "eval_every_timesteps": spec["eval"]["every_timesteps"], "eval_episodes": spec["eval"]["episodes"],
                "checkpoint_every_timesteps": spec["checkpoint"]["every_timesteps"],
                "checkpoint_every_seconds": spec["checkpoint"]["every_seconds"],
                "checkpoint_keep_last": spec["checkpoint"]["keep_last"]}
        bind.execute(jobs.update().where(jobs.c.pk == pk).values(**flat))
    with op.batch_alter_table("jobs") as batch:
        batch.drop_column("spec")
