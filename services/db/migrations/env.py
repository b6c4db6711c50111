"""Alembic environment: runs migrations on the engine microgeo hands in (or the URL)."""

from alembic import context
from sqlalchemy import create_engine

from services.db.models import Base

config = context.config
target_metadata = Base.metadata


def run() -> None:
    engine = config.attributes.get("engine") or create_engine(config.get_main_option("sqlalchemy.url"))
    with engine.connect() as conn:
        context.configure(connection=conn, target_metadata=target_metadata, render_as_batch=True)
        with context.begin_transaction():
            key = config.attributes.get("advisory_lock_key")
            if key is not None and conn.dialect.name == "postgresql":
                # Serializes concurrent first starts: the others wait here, then find the
                # schema at head (PostgreSQL runs the DDL in this same transaction).
                conn.exec_driver_sql(f"SELECT pg_advisory_xact_lock({int(key)})")
            context.run_migrations()
        conn.commit()


run()
