"""schemathesis against the server's OpenAPI spec: generated requests (valid and not) never get a 5xx.

`retroscope serve` runs as a subprocess on the virtual microscope at `--sim-speed 200` (moves and jobs the
generated requests start end quickly); examples are capped per operation so the whole run stays well under a
minute. The live stream (an endless multipart response) is left out: its tests read it part by part.
"""

from __future__ import annotations

import os

import httpx
import pytest
from serve_process import retroscope_serve

schemathesis = pytest.importorskip("schemathesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402

MAX_EXAMPLES = int(os.environ.get("RETROSCOPE_SCHEMATHESIS_EXAMPLES", "30"))
SKIP_PATHS = ("/api/v1/camera/stream.mjpg",)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with retroscope_serve(tmp_path_factory.mktemp("schemathesis"), sim_speed=200, stream_fps=5) as (base, proc):
        yield base, proc


def test_generated_requests_never_get_a_server_error(server):
    base, proc = server
    schema = schemathesis.openapi.from_url(base + "/openapi.json")
    failures: list[str] = []
    statuses: dict[int, int] = {}
    ops = [r.ok() for r in schema.get_all_operations()]
    ops = [op for op in ops if op.path not in SKIP_PATHS]
    assert len(ops) >= 20, [op.path for op in ops]
    for op in ops:
        @settings(max_examples=MAX_EXAMPLES, deadline=None, database=None, derandomize=True,
                  suppress_health_check=list(HealthCheck))
        @given(case=op.as_strategy())
        def check(case):
            r = case.call(base_url=base, timeout=30)
            statuses[r.status_code] = statuses.get(r.status_code, 0) + 1
            if r.status_code >= 500:
                failures.append(f"{case.method} {case.formatted_path} {case.body!r:.200} -> {r.status_code}: "
                                f"{r.text[:300]}")

        check()
        httpx.post(base + "/api/v1/stage/stop", timeout=30)  # jobs the generated requests started end here
        assert proc.poll() is None, "the server died"
    print(f"{len(ops)} operations, responses by status: {dict(sorted(statuses.items()))}")
    assert not failures, "\n".join(failures[:20])
    assert sum(statuses.values()) >= 5 * len(ops) and any(200 <= s < 300 for s in statuses)
    assert httpx.get(base + "/api/v1/status", timeout=10).status_code == 200
