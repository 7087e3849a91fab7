"""Suite-wide set-up and shared fixtures.

The in-process test client speaks as `Host: testserver`, a name the operator would configure (issue 16's Host
check): it is allowed the way an operator allows a name. Fixtures used by several files live here (pytest finds
them; no import needed)."""

import os

from slide_fixtures import library  # noqa: F401  (a capture library in tmp_path, for the slide and PACS tests)

os.environ.setdefault("RETROSCOPE_ALLOWED_HOSTS", "testserver")
