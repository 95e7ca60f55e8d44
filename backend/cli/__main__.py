"""``python -m backend.cli``: the same entry point as ``patchmon``."""

from backend.cli import main

main()
