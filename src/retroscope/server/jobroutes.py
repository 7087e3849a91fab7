"""The job routes: `POST /api/v1/jobs` (any kind), one `POST /api/v1/jobs/{kind}` per job kind — its body the
job's own `Params` (its schema, defaults and descriptions in OpenAPI), as labthings-fastapi builds actions from
their input models —, `GET /job_kinds`, and listing, finishing and cancelling jobs. Fields the server fills from
the session when left out (`Job.fill_defaults`) are optional in a kind's route body."""

# no `from __future__ import annotations`: FastAPI reads each route's body type, a model made at run time

from typing import Any, Optional

from fastapi import APIRouter, Depends
from pydantic import BaseModel, ConfigDict, Field, create_model
from pydantic.fields import FieldInfo

from retroscope.jobs import job_classes
from retroscope.server.clients import client_id

LIST_PARAMS_BYTES = 16_384  # GET /jobs leaves out params larger than this (GET /jobs/{id} has them)


class JobBody(BaseModel):
    model_config = ConfigDict(extra="forbid")

    kind: str = Field(..., min_length=1, max_length=100)
    params: dict[str, Any] = Field(default_factory=dict)


def _job_title(cls) -> str:
    doc = (cls.__doc__ or "").strip().splitlines()
    return doc[0] if doc else cls.kind


def route_body(cls) -> type[BaseModel]:
    """The job's Params fields — types, bounds, defaults, descriptions, as declared — with the required ones
    optional (the server may fill them). The Params' own validators run when the job is submitted (a 422
    naming `params.<field>`), on the parameters as the server completed them."""
    fields: dict[str, Any] = {}
    for name, f in cls.Params.model_fields.items():
        fields[name] = (Optional[f.annotation], FieldInfo.merge_field_infos(f, default=None)) if f.is_required() \
            else (f.annotation, f)
    for name, description in cls.request_fields.items():
        fields[name] = (Optional[str], Field(None, description=description))
    name = "".join(part.title() for part in cls.kind.replace(".", "_").split("_")) + "JobParams"
    return create_model(name, __config__=ConfigDict(extra="forbid"), __doc__=cls.Params.__doc__ or
                        f"{cls.kind} parameters", **fields)  # type: ignore[call-overload]


def _add_job_route(api: APIRouter, jobs: Any, cls) -> None:
    Body = route_body(cls)
    kind = cls.kind

    def start(body: Body, client: str = Depends(client_id)):  # type: ignore[valid-type]
        return jobs.started(jobs.submit(client, kind, body.model_dump(mode="json", exclude_unset=True)))

    api.add_api_route(f"/jobs/{kind}", start, methods=["POST"], status_code=201, name=f"start_{kind}",
                      summary=f"Start a {kind} job", description=_job_title(cls), tags=["jobs"])


def job_router(jobs: Any) -> APIRouter:
    """`jobs`: the server's `JobService`."""
    api = APIRouter(prefix="/api/v1")

    @api.post("/jobs", status_code=201)
    def jobs_post(body: JobBody, client: str = Depends(client_id)):
        return jobs.started(jobs.submit(client, body.kind, body.params))

    @api.get("/job_kinds")
    def job_kinds_get():
        """Every job kind with its parameters' JSON schema (the defaults live there only): what the UI's forms
        are built from; `route` starts one."""
        return {"items": [{"kind": cls.kind, "route": f"/api/v1/jobs/{cls.kind}", "title": _job_title(cls),
                           "params_schema": cls.Params.model_json_schema()} for cls in job_classes()]}

    for cls in job_classes():  # one route per kind, its body the job's own Params (as labthings-fastapi's actions)
        _add_job_route(api, jobs, cls)

    @api.get("/jobs")
    def jobs_list():
        return {"items": [jobs.job_json(i) for i in jobs.runner.list(max_params_bytes=LIST_PARAMS_BYTES)]}

    @api.get("/jobs/{job_id}")
    def jobs_get(job_id: str):
        return jobs.job_json(jobs.runner.info(job_id))

    @api.post("/jobs/{job_id}/finish")
    def jobs_finish(job_id: str, client: str = Depends(client_id)):
        """End a finishable job early and keep its result (a recording); others: 409 (cancel them)."""
        return jobs.finish(client, job_id)

    @api.delete("/jobs/{job_id}")
    def jobs_delete(job_id: str, client: str = Depends(client_id)):
        return jobs.cancel(client, job_id)

    return api
