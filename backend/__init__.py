"""The backend: the ``patchmon`` CLI (``backend.cli``), and next the executor loop, the FastAPI
app, the ORM models and the session recorder. May import every layer below it."""
