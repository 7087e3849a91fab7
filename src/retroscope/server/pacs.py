"""Telepathology routes: the PACS settings, publishing slides (the `publish` job), their state per capture, and
the PACS's slides for the gallery's viewer (QIDO-RS search, WADO-RS frames as tiles).

Hooked into the app by `create_app` with `app.include_router(pacs_router(rt))`. The `PacsService` here keeps
what the routes share: it resumes the outbox on start (a publish interrupted by a restart goes on), publishes
each finished stitched slide when `auto_publish` is set, and caches the level layout of PACS series.

Tiles of a PACS slide come in two forms: the gallery's (`…/tiles` + `…/tiles/{level}/{col}_{row}.jpg`, level 0
the full resolution, the same shape as a local capture's) and Deep Zoom (`…/slide.dzi` + `…/slide_files/
{level}/{col}_{row}.jpeg`), which OpenSeadragon reads as it is. A frame is passed on as the PACS stores it (JPEG);
only edge frames are cropped to the image.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
from dataclasses import dataclass
from typing import Annotated, Optional

import numpy as np
from fastapi import APIRouter, Depends, Path as Path_, Response
from pydantic import BaseModel, ConfigDict, Field

from retroscope.server.errors import ServerError
from retroscope.storage.tiles import Level

log = logging.getLogger(__name__)

UID_PATTERN = r"^[0-9.]{1,64}$"
Uid = Annotated[str, Path_(pattern=UID_PATTERN)]
# the PACS did not answer, or refused: 424 Failed Dependency (a 4xx: this server did not fail; the message says
# what the PACS answered)
PACS_FAILED = 424
SERIES_CACHE = 32  # PACS series whose level layout is kept
MAX_SLIDES = 1000  # whole-slide series a PACS list asks for at most


class PacsSettingsBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    url: str = Field(..., min_length=1, max_length=2000, description="the PACS's DICOMweb root")
    username: Optional[str] = Field(None, max_length=200)
    password: Optional[str] = Field(None, max_length=500, description="write-only; omitted keeps the stored one")
    station_name: Optional[str] = Field(None, max_length=64, description="the stand as the operator names it")
    auto_publish: bool = False
    viewer_url: Optional[str] = Field(None, max_length=2000)


@dataclass(frozen=True)
class PacsLevel(Level):
    """A level of a PACS series: the tile grid of the storage layer's `Level`, and the instance holding it."""

    sop_uid: str = ""


@dataclass(frozen=True)
class PacsSlide:
    study_uid: str
    series_uid: str
    levels: list[PacsLevel]  # full resolution first
    um_per_px: float | None


def _tag(row: dict, tag: str, default=None):
    from retroscope.storage.dicomweb import tag_value

    return tag_value(row, tag, default)


class PacsService:
    def __init__(self, rt) -> None:
        from retroscope.storage.outbox import Outbox

        self.rt = rt
        self.outbox = Outbox(rt.library)
        self._slides: dict[str, PacsSlide] = {}
        self._lock = threading.Lock()
        rt.runner.subscribe(self._on_job_event)
        self.resume()

    # -- configuration --------------------------------------------------------------------------------

    def config(self):
        from retroscope.storage.dicomweb import PacsConfigError, load_pacs_config

        try:
            return load_pacs_config(self.rt.config_dir)
        except PacsConfigError as exc:
            raise ServerError(409, str(exc), "pacs") from None

    def require_config(self):
        cfg = self.config()
        if cfg is None:
            raise ServerError(409, "no PACS is configured: PUT /api/v1/pacs with url (the DICOMweb root) and the "
                                   "credentials, or write pacs.toml in the config dir (docs/telepathology.md)",
                              "pacs")
        return cfg

    def settings(self) -> dict:
        cfg = self.config()
        return {"configured": False} if cfg is None else {"configured": True, **cfg.public()}

    def put_settings(self, client: str, body: PacsSettingsBody) -> dict:
        from pydantic import ValidationError

        from retroscope.storage.dicomweb import PacsConfig, save_pacs_config

        self.rt.control.check_control(client)
        old = self.config()
        data = body.model_dump()
        if data["password"] is None and old is not None and old.username == data["username"]:
            data["password"] = old.password  # write-only: not sent back, kept when not given
        try:
            cfg = PacsConfig.model_validate(data)
        except ValidationError as exc:
            e = exc.errors()[0]
            field = ".".join(str(p) for p in e["loc"])
            raise ServerError(422, f"{field}: {e['msg'].removeprefix('Value error, ')}", field) from None
        save_pacs_config(self.rt.config_dir, cfg)
        return self.settings()

    # -- publishing -----------------------------------------------------------------------------------

    def _submit(self, capture_id: str) -> str:
        params = self.rt.jobs.prepare_params("publish", {"capture_id": capture_id})
        return self.rt.runner.submit("publish", params)

    def publish(self, client: str, capture_id: str) -> dict:
        from retroscope.storage.dicom import NotASlide

        self.rt.control.check_control(client)
        self.rt.gallery.capture(capture_id)  # 404 when there is none
        cfg = self.require_config()
        try:
            pub = self.outbox.enqueue(capture_id, cfg)
        except NotASlide as exc:
            raise ServerError(422, f"capture_id: {exc}", "capture_id") from None
        if pub.state == "sent":
            return {"job_id": None, "publication": pub.model_dump()}
        return {"job_id": self._submit(capture_id), "publication": pub.model_dump()}

    def publication(self, capture_id: str) -> dict:
        self.rt.gallery.capture(capture_id)
        pub = self.outbox.get(capture_id)
        if pub is None:
            raise ServerError(404, f"capture {capture_id} was never published", "id")
        return self._with_viewer(pub.model_dump())

    def publications(self, ids: list[str] | None) -> dict:
        return {"items": {cid: self._with_viewer(p.model_dump()) for cid, p in self.outbox.states(ids).items()}}

    def _with_viewer(self, d: dict) -> dict:
        cfg = self.config()
        if cfg is not None and cfg.viewer_url and d.get("state") == "sent" and d.get("series_uid"):
            d["viewer_url"] = cfg.viewer_url.format(study=d["study_uid"], series=d["series_uid"],
                                                    orthanc_series=orthanc_series_id(d["study_uid"], d["series_uid"]))
        return d

    def resume(self) -> None:
        """Publications left queued or sending by the last run go on (each as a publish job)."""
        try:
            pending = self.outbox.pending()
            if pending and self.config() is not None:
                for p in pending:
                    log.info("resuming the publication of capture %s (%s)", p.capture_id, p.state)
                    self._submit(p.capture_id)
        except Exception:
            log.exception("resuming the PACS outbox")

    def _on_job_event(self, ev) -> None:
        from retroscope.acquisition import JobState

        if ev.kind != "stitch" or ev.event != "state" or ev.state is not JobState.completed:
            return
        try:
            cfg = self.config()
            cid = (ev.data or {}).get("capture_id")
            if cfg is not None and cfg.auto_publish and cid:
                self.outbox.enqueue(cid, cfg)
                self._submit(cid)
        except Exception:
            log.exception("auto-publishing the stitched slide of job %s", ev.job_id)

    # -- the PACS's slides ----------------------------------------------------------------------------

    def _client(self):
        from retroscope.storage.dicomweb import DicomWebClient

        return DicomWebClient(self.require_config())

    def _pacs_call(self, fn):
        from retroscope.storage.dicomweb import PacsRefused, PacsUnreachable

        try:
            return fn()
        except PacsUnreachable as exc:
            raise ServerError(PACS_FAILED, str(exc), "pacs") from None
        except PacsRefused as exc:
            raise ServerError(404 if exc.status == 404 else PACS_FAILED, str(exc), "pacs") from None

    def slides(self, slide_id: str | None = None) -> dict:
        """Whole-slide series in the PACS (QIDO-RS, modality SM), newest first."""
        def q():
            with self._client() as c:
                return c.series(Modality="SM", limit=str(MAX_SLIDES))
        items = []
        for r in self._pacs_call(q):
            item = {"study_uid": _tag(r, "0020000D"), "series_uid": _tag(r, "0020000E"),
                    "slide_id": _tag(r, "00400512") or _tag(r, "00200010") or None, "study": _tag(r, "00081030"),
                    "series": _tag(r, "0008103E"), "date": _tag(r, "00080021") or _tag(r, "00080020"),
                    "time": _tag(r, "00080031") or _tag(r, "00080030"), "station": _tag(r, "00081010"),
                    "operator": _tag(r, "00081070"), "manufacturer": _tag(r, "00080070"),
                    "instances": _tag(r, "00201209")}
            if slide_id and slide_id not in (item["slide_id"] or "") and slide_id not in (item["study"] or ""):
                continue
            items.append(item)
        items.sort(key=lambda i: (i["date"] or "", i["time"] or ""), reverse=True)
        return {"items": items}

    def slide(self, study_uid: str, series_uid: str) -> PacsSlide:
        key = f"{study_uid}/{series_uid}"
        with self._lock:
            hit = self._slides.get(key)
        if hit is not None:
            return hit
        meta = self._pacs_call(lambda: self._meta(study_uid, series_uid))
        levels, spacing = [], None
        for ds in meta:
            kinds = [str(v) for v in ((ds.get("00080008") or {}).get("Value") or [])]
            if "VOLUME" not in kinds or _tag(ds, "00480006") is None:
                continue
            levels.append(PacsLevel(0, int(_tag(ds, "00480006")), int(_tag(ds, "00480007")), int(_tag(ds, "00280011")),
                                    sop_uid=_tag(ds, "00080018")))
            if spacing is None or levels[-1].width == max(lv.width for lv in levels):
                try:
                    pm = ds["52009229"]["Value"][0]["00289110"]["Value"][0]["00280030"]["Value"]
                    spacing = float(pm[1]) * 1000.0  # mm → µm (column spacing)
                except (KeyError, IndexError, TypeError, ValueError):
                    pass
        if not levels:
            raise ServerError(404, f"series {series_uid} in the PACS has no whole-slide volume images", "series_uid")
        levels = [dataclasses.replace(lv, level=k) for k, lv in enumerate(sorted(levels, key=lambda lv: -lv.width))]
        slide = PacsSlide(study_uid, series_uid, levels, spacing)
        with self._lock:
            self._slides[key] = slide
            while len(self._slides) > SERIES_CACHE:
                self._slides.pop(next(iter(self._slides)))
        return slide

    def _meta(self, study_uid: str, series_uid: str) -> list[dict]:
        with self._client() as c:
            return c.series_metadata(study_uid, series_uid)

    def tiles_info(self, study_uid: str, series_uid: str) -> dict:
        s = self.slide(study_uid, series_uid)
        w0 = s.levels[0].width
        return {"tile_size": s.levels[0].tile, "width": w0, "height": s.levels[0].height, "um_per_px": s.um_per_px,
                "levels": [{**lv.as_dict(), "downsample": round(w0 / lv.width)} for lv in s.levels],
                "study_uid": study_uid, "series_uid": series_uid}

    def frame(self, study_uid: str, series_uid: str, level: int, col: int, row: int) -> bytes:
        """The JPEG of one tile, cropped at the right and bottom edges."""
        s = self.slide(study_uid, series_uid)
        if not 0 <= level < len(s.levels):
            raise ServerError(404, f"level: {level} is outside 0..{len(s.levels) - 1}", "level")
        lv = s.levels[level]
        if not (0 <= col < lv.cols and 0 <= row < lv.rows):
            raise ServerError(404, f"col_row: {col}_{row} is outside level {level}'s {lv.cols}×{lv.rows} tiles",
                              "col_row")
        n = row * lv.cols + col + 1

        def get():
            with self._client() as c:
                return c.frames(study_uid, series_uid, lv.sop_uid, [n])[0]
        data = self._pacs_call(get)
        w, h = min(lv.tile, lv.width - col * lv.tile), min(lv.tile, lv.height - row * lv.tile)
        if (w, h) == (lv.tile, lv.tile):
            return data
        return _encode(_decode(data)[:h, :w])

    # -- Deep Zoom (OpenSeadragon) ---------------------------------------------------------------------

    def dzi(self, study_uid: str, series_uid: str) -> str:
        s = self.slide(study_uid, series_uid)
        lv = s.levels[0]
        return ('<?xml version="1.0" encoding="UTF-8"?>\n<Image xmlns="http://schemas.microsoft.com/deepzoom/2008" '
                f'Format="jpeg" Overlap="0" TileSize="{lv.tile}"><Size Width="{lv.width}" Height="{lv.height}"/>'
                '</Image>\n')

    def dzi_tile(self, study_uid: str, series_uid: str, dz_level: int, col: int, row: int) -> bytes:
        """Deep Zoom level `dz_level` (its top level is the full resolution): a PACS level's frame where one has
        that scale, else the coarsest level scaled down (these are one tile)."""
        import cv2

        s = self.slide(study_uid, series_uid)
        w0, h0 = s.levels[0].width, s.levels[0].height
        top = math.ceil(math.log2(max(w0, h0)))
        if not 0 <= dz_level <= top:
            raise ServerError(404, f"level: {dz_level} is outside 0..{top}", "level")
        down = 2 ** (top - dz_level)
        for k, lv in enumerate(s.levels):
            if abs(w0 / lv.width - down) < 0.01 * down + 1e-9 or (down == 1 and k == 0):
                return self.frame(study_uid, series_uid, k, col, row)
        coarse = len(s.levels) - 1
        lv = s.levels[coarse]
        if (col, row) != (0, 0) or down < w0 / lv.width:
            raise ServerError(404, f"col_row: {col}_{row} is outside Deep Zoom level {dz_level}", "col_row")
        img = np.zeros((lv.height, lv.width, 3), np.uint8)
        for r in range(lv.rows):
            for c in range(lv.cols):
                t = _decode(self.frame(study_uid, series_uid, coarse, c, r))
                img[r * lv.tile:r * lv.tile + t.shape[0], c * lv.tile:c * lv.tile + t.shape[1]] = t
        size = (max(1, math.ceil(w0 / down)), max(1, math.ceil(h0 / down)))
        return _encode(cv2.resize(img, size, interpolation=cv2.INTER_AREA))


def _decode(jpeg: bytes) -> np.ndarray:
    import cv2

    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ServerError(PACS_FAILED, "the PACS sent a frame that is not a JPEG", "pacs")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _encode(rgb: np.ndarray) -> bytes:
    from retroscope.storage.tiles import encode_jpeg

    return encode_jpeg(rgb, quality=90)


def orthanc_series_id(study_uid: str, series_uid: str) -> str:
    """Orthanc's own id of a series (SHA-1 of patient id | study | series, in 5 groups), for its WSI viewer URL.
    Our slides carry no patient id."""
    import hashlib

    h = hashlib.sha1(f"|{study_uid}|{series_uid}".encode()).hexdigest()
    return "-".join(h[i:i + 8] for i in range(0, 40, 8))


def pacs_router(rt) -> APIRouter:
    from retroscope.server.clients import client_id

    svc = PacsService(rt)
    rt.pacs = svc
    api = APIRouter(prefix="/api/v1", tags=["pacs"])

    @api.get("/pacs")
    def pacs_settings():
        """The configured PACS (never the password)."""
        return svc.settings()

    @api.put("/pacs")
    def pacs_settings_put(body: PacsSettingsBody, client: str = Depends(client_id)):
        return svc.put_settings(client, body)

    @api.post("/captures/{capture_id}/publish", status_code=202)
    def capture_publish(capture_id: str, client: str = Depends(client_id)):
        """Publish a stitched slide to the PACS (a `publish` job); 422 when the capture is not a slide."""
        return svc.publish(client, capture_id)

    @api.get("/captures/{capture_id}/publication")
    def capture_publication(capture_id: str):
        return svc.publication(capture_id)

    @api.get("/publications")
    def publications(ids: Optional[str] = None):
        """Publication state per capture (`ids`: comma-separated capture ids; all when absent)."""
        return svc.publications([i for i in ids.split(",") if i] if ids else None)

    @api.get("/pacs/slides")
    def pacs_slides(slide_id: Optional[str] = None):
        return svc.slides(slide_id)

    @api.get("/pacs/slides/{study_uid}/{series_uid}/tiles")
    def pacs_tiles(study_uid: Uid, series_uid: Uid):
        return svc.tiles_info(study_uid, series_uid)

    @api.get("/pacs/slides/{study_uid}/{series_uid}/tiles/{level}/{col}_{row}.jpg")
    def pacs_tile(study_uid: Uid, series_uid: Uid, level: int = Path_(..., ge=0, le=64),
                  col: int = Path_(..., ge=0, le=10**6), row: int = Path_(..., ge=0, le=10**6)):
        return Response(svc.frame(study_uid, series_uid, level, col, row), media_type="image/jpeg",
                        headers={"Cache-Control": "max-age=3600"})

    @api.get("/pacs/slides/{study_uid}/{series_uid}/slide.dzi")
    def pacs_dzi(study_uid: Uid, series_uid: Uid):
        return Response(svc.dzi(study_uid, series_uid), media_type="application/xml")

    @api.get("/pacs/slides/{study_uid}/{series_uid}/slide_files/{level}/{col}_{row}.jpeg")
    def pacs_dzi_tile(study_uid: Uid, series_uid: Uid, level: int = Path_(..., ge=0, le=64),
                      col: int = Path_(..., ge=0, le=10**6), row: int = Path_(..., ge=0, le=10**6)):
        return Response(svc.dzi_tile(study_uid, series_uid, level, col, row), media_type="image/jpeg",
                        headers={"Cache-Control": "max-age=3600"})

    return api
