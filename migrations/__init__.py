"""The schema's alembic migrations (``env.py``, ``versions/``), shipped in the wheel beside
``services`` so that ``services.storage.db.MIGRATIONS`` finds them in an installed package too."""
