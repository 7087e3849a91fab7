"""Fixtures shared by several test files (pytest finds them here; no import needed)."""

from slide_fixtures import library  # noqa: F401  (a capture library in tmp_path, for the slide and PACS tests)
