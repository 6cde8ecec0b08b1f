"""Synthetic worlds rendered into the real on-disk dataset layouts (for tests and demos)."""
