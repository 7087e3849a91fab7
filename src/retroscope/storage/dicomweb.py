"""The PACS: its configuration (`pacs.toml` in the config dir) and a DICOMweb client (httpx).

`pacs.toml` (mode 0600; credentials live here only, never in the catalog or a log line)::

    url = "http://pacs.lab.example:8042/dicom-web"   # the DICOMweb root (Orthanc: <orthanc>/dicom-web)
    username = "microscope-3"                         # HTTP basic auth; leave out when the PACS needs none
    password = "…"
    station_name = "Optiphot 66, bench 3"             # the stand as the operator names it (DICOM StationName)
    auto_publish = false                              # publish every finished stitched slide
    viewer_url = "http://pacs.lab.example:8042/wsi/app/viewer.html?series={orthanc_series}"  # optional

The client speaks STOW-RS (one instance per request, so an interrupted publish resumes instance by instance),
QIDO-RS (which instances, series and studies the PACS has) and WADO-RS (frames, metadata). Errors:
`PacsUnreachable` (no answer: retry later) and `PacsRefused` (the PACS answered no: its status and text are
in the message; 401/403 are not retried).
"""

from __future__ import annotations

import os
import re
import tomllib
import uuid
from pathlib import Path
from typing import Any, Iterable

import httpx
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from retroscope.atomic import write_bytes_atomic

CONFIG_NAME = "pacs.toml"
TIMEOUT_S = 60.0  # one STOW of a full-resolution level can be tens of MB over a slow link
CONNECT_TIMEOUT_S = 10.0  # a PACS that is off (or an unroutable address) is known sooner
ANSWER_CHARS = 300  # how much of the PACS's answer an error message quotes


class PacsConfigError(ValueError):
    pass


class PacsConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    url: str = Field(..., min_length=1, max_length=2000, description="the DICOMweb root URL")
    username: str | None = Field(None, max_length=200)
    password: str | None = Field(None, max_length=500, repr=False)
    station_name: str | None = Field(None, max_length=64, description="the stand as the operator names it")
    auto_publish: bool = False
    viewer_url: str | None = Field(None, max_length=2000,
                                   description="a series in the PACS's own viewer: {study}, {series} and "
                                               "{orthanc_series} are filled in")

    @field_validator("url")
    @classmethod
    def _url(cls, v: str) -> str:
        if not re.match(r"^https?://[^/\s]+", v):
            raise ValueError(f"must be an http:// or https:// URL (got {v!r})")
        if re.match(r"^https?://[^/]*@", v):  # the URL is stored and shown: credentials go in their own keys
            raise ValueError("must not carry credentials (user:password@); give username and password instead")
        return v.rstrip("/")

    def public(self) -> dict[str, Any]:
        """What may be shown or logged: everything but the password."""
        d = self.model_dump(exclude={"password"})
        d["password_set"] = bool(self.password)
        return d


def load_pacs_config(config_dir: Path) -> PacsConfig | None:
    """The configured PACS, None when `pacs.toml` is absent; `PacsConfigError` naming each bad key."""
    path = Path(config_dir) / CONFIG_NAME
    if not path.exists():
        return None
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
        return PacsConfig.model_validate(data)
    except tomllib.TOMLDecodeError as e:
        raise PacsConfigError(f"{path}: not valid TOML ({e})") from None
    except ValidationError as e:
        parts = [f"{'.'.join(str(p) for p in err['loc'])}: {err['msg'].removeprefix('Value error, ')}"
                 for err in e.errors()]
        raise PacsConfigError(f"{path}: " + "; ".join(parts)) from None


def save_pacs_config(config_dir: Path, cfg: PacsConfig) -> Path:
    """Write `pacs.toml` (0600: it holds the password)."""
    path = Path(config_dir) / CONFIG_NAME
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = []
    for k, v in cfg.model_dump(exclude_none=True).items():
        if isinstance(v, bool):
            lines.append(f"{k} = {'true' if v else 'false'}")
        else:
            lines.append(f'{k} = "' + str(v).replace("\\", "\\\\").replace('"', '\\"') + '"')
    write_bytes_atomic(path, ("\n".join(lines) + "\n").encode("utf-8"))
    os.chmod(path, 0o600)
    return path


class PacsError(RuntimeError):
    def __init__(self, message: str, status: int | None = None, answer: str = "") -> None:
        super().__init__(message)
        self.status = status
        self.answer = answer


class PacsUnreachable(PacsError):
    """No answer (connection refused, timeout, DNS): worth retrying later. `reached`: the request may have
    arrived (the connection was made, the answer was lost)."""

    def __init__(self, message: str, reached: bool) -> None:
        super().__init__(message)
        self.reached = reached


class PacsRefused(PacsError):
    """The PACS answered with an error status."""

    @property
    def retryable(self) -> bool:
        return self.status is not None and (self.status >= 500 or self.status in (408, 429))


def _answer_text(r: httpx.Response) -> str:
    text = r.text.strip().replace("\n", " ")
    return text[:ANSWER_CHARS] or r.reason_phrase


def _multipart(parts: Iterable[bytes], content_type: str) -> tuple[bytes, str]:
    boundary = uuid.uuid4().hex
    body = bytearray()
    for p in parts:
        body += f"--{boundary}\r\nContent-Type: {content_type}\r\n\r\n".encode() + p + b"\r\n"
    body += f"--{boundary}--\r\n".encode()
    return bytes(body), f'multipart/related; type="{content_type}"; boundary={boundary}'


def parse_multipart(body: bytes, content_type: str) -> list[bytes]:
    """The parts of a multipart/related answer (WADO-RS frames), headers dropped."""
    m = re.search(r'boundary="?([^";]+)"?', content_type)
    if not m:
        raise PacsError(f"the PACS answered {content_type!r}, not a multipart answer")
    delim = b"--" + m.group(1).encode()
    out = []
    for chunk in body.split(delim)[1:]:
        if chunk.startswith(b"--"):
            break
        head, sep, data = chunk.partition(b"\r\n\r\n")
        if not sep:
            continue
        out.append(data[:-2] if data.endswith(b"\r\n") else data)
    return out


# QIDO include fields of a series row: manufacturer, station, operator, description, date, time, container id,
# study id and description
SERIES_FIELDS = ("00080070", "00081010", "00081070", "0008103E", "00080021", "00080031", "00400512", "00200010",
                 "00081030", "00080020", "00080030")


class DicomWebClient:
    """STOW-RS, QIDO-RS and WADO-RS against one PACS."""

    def __init__(self, cfg: PacsConfig, *, timeout_s: float = TIMEOUT_S) -> None:
        self.cfg = cfg
        auth = (cfg.username, cfg.password or "") if cfg.username else None
        self._http = httpx.Client(base_url=cfg.url, auth=auth,
                                  timeout=httpx.Timeout(timeout_s, connect=min(timeout_s, CONNECT_TIMEOUT_S)))

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> "DicomWebClient":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _request(self, method: str, path: str, what: str, **kw) -> httpx.Response:
        try:
            r = self._http.request(method, path, **kw)
        except httpx.TransportError as e:
            reached = not isinstance(e, (httpx.ConnectError, httpx.ConnectTimeout))
            raise PacsUnreachable(f"{what}: the PACS at {self.cfg.url} does not answer ({type(e).__name__}: "
                                  f"{e or 'no detail'})", reached) from None
        if r.status_code >= 400:
            answer = _answer_text(r)
            hint = ""
            if r.status_code in (401, 403):
                hint = " (check username and password in pacs.toml in the config dir)"
            raise PacsRefused(f"{what}: the PACS answered {r.status_code} {r.reason_phrase}: {answer}{hint}",
                              r.status_code, answer)
        return r

    # -- STOW-RS --------------------------------------------------------------------------------------

    def store(self, dicom: bytes, study_uid: str | None = None) -> dict:
        """Store one instance; returns the STOW answer (DICOM JSON). A failure the PACS reports inside a
        200/202 answer (FailedSOPSequence) raises `PacsRefused` too."""
        body, ctype = _multipart([dicom], "application/dicom")
        path = f"/studies/{study_uid}" if study_uid else "/studies"
        r = self._request("POST", path, "STOW-RS", content=body,
                          headers={"Content-Type": ctype, "Accept": "application/dicom+json"})
        try:
            answer = r.json() if r.content else {}
        except ValueError:
            answer = {}
        failed = (answer.get("00081198") or {}).get("Value") if isinstance(answer, dict) else None
        if failed:
            raise PacsRefused(f"STOW-RS: the PACS refused the instance: {str(failed)[:ANSWER_CHARS]}",
                              r.status_code, str(failed)[:ANSWER_CHARS])
        return answer

    # -- QIDO-RS --------------------------------------------------------------------------------------

    def _qido(self, path: str, params: dict | None = None) -> list[dict]:
        r = self._request("GET", path, "QIDO-RS", params=params or {}, headers={"Accept": "application/dicom+json"})
        if r.status_code == 204 or not r.content:
            return []
        return r.json()

    def instances(self, study_uid: str, series_uid: str) -> set[str]:
        """SOP Instance UIDs the PACS has in this series."""
        rows = self._qido(f"/studies/{study_uid}/series/{series_uid}/instances")
        return {v for row in rows for v in _values(row, "00080018")}

    def series(self, **filters: str) -> list[dict]:
        """QIDO-RS series search (DICOM JSON rows), e.g. `series(Modality="SM")`, with the attributes a slide
        list shows (Orthanc returns only its main tags for "all")."""
        params = {**filters, "includefield": list(SERIES_FIELDS)}
        return self._qido("/series", params)

    def studies(self, **filters: str) -> list[dict]:
        return self._qido("/studies", {**filters, "includefield": "all"})

    # -- WADO-RS --------------------------------------------------------------------------------------

    def series_metadata(self, study_uid: str, series_uid: str) -> list[dict]:
        r = self._request("GET", f"/studies/{study_uid}/series/{series_uid}/metadata", "WADO-RS metadata",
                          headers={"Accept": "application/dicom+json"})
        return r.json()

    def frames(self, study_uid: str, series_uid: str, sop_uid: str, numbers: list[int]) -> list[bytes]:
        """Frames (1-based numbers) as stored (JPEG for our slides)."""
        nums = ",".join(str(n) for n in numbers)
        r = self._request("GET", f"/studies/{study_uid}/series/{series_uid}/instances/{sop_uid}/frames/{nums}",
                          "WADO-RS frames",
                          headers={"Accept": 'multipart/related; type="application/octet-stream"; '
                                             "transfer-syntax=*"})
        return parse_multipart(r.content, r.headers.get("content-type", ""))


def _values(row: dict, tag: str) -> list:
    return list((row.get(tag) or {}).get("Value") or [])


def tag_value(row: dict, tag: str, default: Any = None) -> Any:
    """The first value of a DICOM JSON attribute (a PN as its text)."""
    vals = _values(row, tag)
    if not vals:
        return default
    v = vals[0]
    return v.get("Alphabetic", default) if isinstance(v, dict) else v
