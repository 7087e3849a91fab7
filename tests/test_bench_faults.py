"""CI's short fault corpus (issue 16): `retroscope bench faults --quick --json` against a real server with the
emulator in its own process. Outcomes, never times (the machine may be busy)."""

from __future__ import annotations

import json
import os
import subprocess
import sys


def test_quick_fault_corpus_outcomes():
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}
    p = subprocess.run([sys.executable, "-m", "retroscope.cli", "bench", "faults", "--quick", "--json"],
                       capture_output=True, text=True, timeout=1200, env=env)
    assert p.returncode == 0, p.stderr[-3000:]
    r = json.loads(p.stdout)
    why = json.dumps(r)[:3000] + "\n" + p.stderr[-1500:]  # the whole outcome, should an assertion fail
    assert set(r) >= {"estop", "link_drops", "disk_full", "bad_requests", "soak"}, why
    assert set(r["estop"]) >= {"trials", "commands_after_stop", "stop_ms_p95", "false_success"}, why
    assert set(r["link_drops"]) >= {"trials", "recovered", "recover_s_max", "status_5xx"}, why
    assert set(r["disk_full"]) >= {"trials", "crashes", "orphans", "catalog_ok"}, why
    assert set(r["bad_requests"]) >= {"sent", "5xx", "status_p95_ms_after"}, why
    assert set(r["soak"]) >= {"minutes", "rss_growth_mb", "errors"}, why
    assert r["estop"]["trials"] >= 4, why  # three job kinds stopped mid-run, and one stop with the link down
    assert r["estop"]["commands_after_stop"] == 0 and r["estop"]["false_success"] == 0, why
    assert r["link_drops"]["recovered"] == r["link_drops"]["trials"] >= 1, why
    assert r["link_drops"]["status_5xx"] == 0, why
    assert r["disk_full"]["crashes"] == 0 and r["disk_full"]["orphans"] == 0 and r["disk_full"]["catalog_ok"], why
    if "skipped" not in r["disk_full"]:
        assert r["disk_full"]["trials"] == 5 and all(w.get("clear_message", True)
                                                     for w in r["disk_full"]["writers"].values()), why
    assert r["bad_requests"]["sent"] >= 500 and r["bad_requests"]["5xx"] == 0, why
    assert r["soak"]["errors"] == 0, why
