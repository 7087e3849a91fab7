"""A real Orthanc for the PACS tests (`retroscope.bench.orthanc`), skipped where Orthanc is not installed."""

from __future__ import annotations

import pytest

from retroscope.bench import orthanc as _orthanc
from retroscope.bench.orthanc import PASSWORD, USER, free_port  # noqa: F401

try:
    _orthanc.find_orthanc()
    MISSING = None
except _orthanc.OrthancMissing as e:
    MISSING = str(e)


class OrthancServer(_orthanc.OrthancServer):
    def __init__(self, *a, **kw) -> None:
        if MISSING:
            pytest.skip(MISSING)
        super().__init__(*a, **kw)
