"""Suite-wide set-up: the in-process test client speaks as `Host: testserver`, a name the operator would
configure (issue 16's Host check): it is allowed the way an operator allows a name."""

import os

os.environ.setdefault("RETROSCOPE_ALLOWED_HOSTS", "testserver")
