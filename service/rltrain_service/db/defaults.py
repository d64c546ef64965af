"""The storage settings' defaults, in one place: ``settings.Settings`` declares them, and ``db.engine.Database``
falls back to them when it is built without settings (tests, tools). No imports, so the settings stay cheap
to load."""

#: Seconds a SQLite write waits for another process's write lock before it fails as a transient fault
#: (workers retry it, the API answers 503): ``database_lock_timeout``.
LOCK_TIMEOUT = 10.0
#: PostgreSQL: connections the main pool keeps open, and how many more it opens under load (SQLAlchemy's
#: defaults): ``db_pool_size`` and ``db_max_overflow``. The event loop's asynchronous pool
#: (``Database.run_in_loop``) keeps twice ``pool_size`` open, with the same overflow.
POOL_SIZE = 5
MAX_OVERFLOW = 10
