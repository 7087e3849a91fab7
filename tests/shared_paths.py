"""Where the project's shared folder (design notes, reference sim config, tools) is, for tests.

It sits beside the checkout (`../shared`); `RETROSCOPE_SHARED_DIR` overrides; /work/shared is the
development machine's copy, for checkouts made elsewhere (a fresh clone in /tmp)."""

from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def shared_file(*parts: str) -> Path | None:
    """The first existing `shared/<parts...>`, or None."""
    roots = [os.environ.get("RETROSCOPE_SHARED_DIR"), os.environ.get("RETROSCOPE_SHARED"),
             str(REPO.parent / "shared"), "/work/shared"]
    for root in roots:
        if root and (Path(root).joinpath(*parts)).is_file():
            return Path(root).joinpath(*parts)
    return None
