"""Suite-wide set-up and shared fixtures.

The in-process test client speaks as `Host: testserver`, a name the operator would configure (issue 16's Host
check): it is allowed the way an operator allows a name. Fixtures used by several files live here (pytest finds
them; no import needed)."""

import os
import signal

from slide_fixtures import library  # noqa: F401  (a capture library in tmp_path, for the slide and PACS tests)

os.environ.setdefault("RETROSCOPE_ALLOWED_HOSTS", "testserver")

# The suite's children are interrupted as a user interrupts them (Ctrl-C: SIGINT). A suite started in the
# background (`cmd &`, nohup) inherits SIGINT ignored, and so would every child (an ignored signal stays ignored
# across exec): `retroscope home` and `retroscope sim sangaboard` then never saw their Ctrl-C. Python's own
# handler here is reset to the default in each child, which Python turns into KeyboardInterrupt again.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)
