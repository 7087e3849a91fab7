"""Jobs describe themselves: each kind's route, UI form and CLI options come from (or are checked against) its
Params, so a default exists once; and docs/jobs.md's example job gets its route, form and verb with no edit
anywhere else."""

from __future__ import annotations

import importlib
import json
import re
import sys
import time
from pathlib import Path

import pytest
import typer.main
from fastapi.testclient import TestClient
from typer.testing import CliRunner

from retroscope.cli import app as cli_app
from retroscope.jobs import job_class, job_classes, job_kinds, registry
from retroscope.server import build_runtime, create_app

ROOT = Path(__file__).resolve().parents[1]
WEB = ROOT / "src" / "retroscope" / "server" / "web"
EXAMPLE_KIND = "example.focus_score"


@pytest.fixture(scope="module")
def example_module(tmp_path_factory):
    """docs/jobs.md's example, saved as a module of its own and imported, as a lab would add one."""
    text = (ROOT / "docs" / "jobs.md").read_text(encoding="utf-8")
    code = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    d = tmp_path_factory.mktemp("lab")
    (d / "lab_jobs_example.py").write_text(code, encoding="utf-8")
    sys.path.insert(0, str(d))
    try:
        yield importlib.import_module("lab_jobs_example")
    finally:
        sys.path.remove(str(d))
        sys.modules.pop("lab_jobs_example", None)
        registry._registry.pop(EXAMPLE_KIND, None)  # noqa: SLF001  (the other tests see the package's kinds)


@pytest.fixture(scope="module")
def client(example_module, tmp_path_factory):
    d = tmp_path_factory.mktemp("server")
    rt = build_runtime(sim=True, sim_speed=50, serial=False, config_dir=d / "cfg", data_dir=d / "data",
                       stream_fps=2)
    try:
        with TestClient(create_app(rt), headers={"X-Client-Id": "tester"}) as c:
            yield c
    finally:
        rt.close()


def test_every_kind_has_its_route_with_the_params_schema(client):
    spec = client.get("/openapi.json").json()
    schemas = spec["components"]["schemas"]
    for cls in job_classes():
        op = spec["paths"][f"/api/v1/jobs/{cls.kind}"]["post"]
        ref = op["requestBody"]["content"]["application/json"]["schema"]["$ref"].rsplit("/", 1)[1]
        props = schemas[ref]["properties"]
        assert set(props) == set(cls.Params.model_fields) | set(cls.request_fields), cls.kind
        own = cls.Params.model_json_schema()["properties"]
        for name, f in cls.Params.model_fields.items():
            if not f.is_required() and not isinstance(own[name].get("default"), dict):  # (a nested plan: its own)
                assert props[name].get("default") == own[name].get("default"), (cls.kind, name)
    kinds = {k["kind"]: k for k in client.get("/api/v1/job_kinds").json()["items"]}
    assert set(kinds) == set(job_kinds())
    assert kinds["calibrate.backlash"]["params_schema"]["properties"]["reversals"]["default"] == 4


def test_a_bad_value_on_a_kind_route_names_the_field(client):
    r = client.post("/api/v1/jobs/calibrate.backlash", json={"reversals": 0})
    assert r.status_code == 422 and r.json()["field"] == "reversals", r.text
    r = client.post("/api/v1/jobs/stitch", json={"capture_id": "nope"})
    assert r.status_code == 422 and r.json()["field"] == "params.capture_id", r.text


def test_the_ui_forms_take_their_defaults_from_the_schema():
    app_js = (WEB / "app.js").read_text(encoding="utf-8")
    assert "JOB_PARAMS" not in app_js  # the job buttons send {}: the job's own defaults
    cal = (WEB / "calibrate.js").read_text(encoding="utf-8")
    wizards = re.findall(r'kind: "(calibrate\.\w+)".*?fields: \[(.*?)\]\s*,\s*\n', cal, re.S)
    assert len(wizards) == 6  # the five steps and the whole chain (calibrate.all)
    for kind, fields in wizards:
        params = job_class(kind).Params.model_fields
        for name, rest in re.findall(r'\{ name: "(\w+)"([^}]*)\}', fields):
            assert name in params, (kind, name)
            # a value of its own only where the wizard makes a choice (which objective), never a number
            assert not re.search(r"value: [\d.]+", rest), (kind, name, rest)


def _cli_defaults(group: str) -> dict[str, dict[str, object]]:
    cmd = typer.main.get_command(cli_app).commands[group]
    return {name: {p.name: p.default for p in c.params} for name, c in cmd.commands.items()}


def test_the_calibrate_verbs_defaults_are_the_jobs():
    checked = 0
    for verb, defaults in _cli_defaults("calibrate").items():
        params = job_class("calibrate." + verb.replace("-", "_")).Params.model_fields
        for name, default in defaults.items():
            if name not in params or name in ("objective", "config_dir"):  # the CLI names these itself
                continue
            want = params[name].get_default(call_default_factory=True)
            got = [a.strip() for a in default.split(",")] if isinstance(want, list) else default
            assert got == want, (verb, name, default, want)
            checked += 1
    assert checked >= 6


def test_the_docs_example_gets_its_route_form_and_verb(client, example_module):
    assert EXAMPLE_KIND in job_kinds()
    spec = client.get("/openapi.json").json()
    assert f"/api/v1/jobs/{EXAMPLE_KIND}" in spec["paths"]
    form = {k["kind"]: k for k in client.get("/api/v1/job_kinds").json()["items"]}[EXAMPLE_KIND]
    assert form["params_schema"]["properties"]["frames"]["default"] == 3  # what the UI's form is built from
    r = client.post(f"/api/v1/jobs/{EXAMPLE_KIND}", json={"frames": 2})
    assert r.status_code == 201, r.text
    t_end = time.monotonic() + 120
    while (job := client.get(f"/api/v1/jobs/{r.json()['id']}").json())["state"] not in ("completed", "failed"):
        assert time.monotonic() < t_end, job
        time.sleep(0.1)
    assert job["state"] == "completed" and job["result"]["frames"] == 2 and job["result"]["mean_score"] > 0, job
    out = CliRunner().invoke(cli_app, ["job", EXAMPLE_KIND, "frames=2", "--json"])
    assert out.exit_code == 0, out.output
    result = json.loads(out.output.strip().splitlines()[-1])
    assert result["frames"] == 2 and result["mean_score"] > 0
    listing = CliRunner().invoke(cli_app, ["job", "--list"])
    assert EXAMPLE_KIND in listing.output and "frames (default 3): frames to score" in listing.output
