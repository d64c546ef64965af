"""Agents: one file per algorithm, shared pieces in ``common``; nothing here knows HTTP or the database."""
