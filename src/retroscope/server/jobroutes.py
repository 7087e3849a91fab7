"""`POST /api/v1/jobs/{kind}`: one route per job kind, its body the job's own `Params` (its schema, defaults and
descriptions in OpenAPI), as labthings-fastapi builds actions from their input models. Fields the server fills
from the session when left out (`Job.fill_defaults`) are optional in the route's body."""

# no `from __future__ import annotations`: FastAPI reads each route's body type, a model made at run time

from typing import Any, Callable, Optional

from fastapi import APIRouter, Depends
from pydantic import BaseModel, ConfigDict, Field, create_model
from pydantic.fields import FieldInfo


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


def _add_job_route(api: APIRouter, rt: Any, cls, client_id: Callable[..., str]) -> None:
    Body = route_body(cls)
    kind = cls.kind

    def start(body: Body, client: str = Depends(client_id)):  # type: ignore[valid-type]
        job_id = rt.submit_job(client, kind, body.model_dump(mode="json", exclude_unset=True))
        info = rt.runner.info(job_id)
        return {"id": job_id, "state": info.state.value, "kind": info.kind}

    api.add_api_route(f"/jobs/{kind}", start, methods=["POST"], status_code=201, name=f"start_{kind}",
                      summary=f"Start a {kind} job", description=_job_title(cls), tags=["jobs"])
