"""Storage: SQLAlchemy models, the engine with its SQLite settings, and migrations."""
