"""The capture library as the server serves it: query, one capture, its file, preview and tile pyramid, its
catalog fields (tags, name, slide), deletion. `capture_router` holds the `/captures` routes."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Callable, Optional

from fastapi import APIRouter, Depends, Query, Response
from fastapi import Path as Path_
from fastapi.responses import FileResponse
from pydantic import Field

from retroscope.server.bodies import Body
from retroscope.server.clients import client_id
from retroscope.server.errors import ServerError

MAX_TAG_FILTERS = 50  # ≥ 999 made SQLite fail (a 500)


class CaptureService:
    def __init__(self, library, events, check_control: Callable[[str], None]) -> None:
        self.library = library
        self._events = events
        self._check_control = check_control

    def capture_file(self, capture_id: str, role: str = "main") -> Path:
        rec = self._capture(capture_id)
        f = next((f for f in rec.files if f.role == role), None)
        path = self.library.abspath(f.path if f is not None else rec.path)
        if not path.exists():
            raise ServerError(404, f"capture {capture_id}: its file {path} is missing")
        return path

    def _capture(self, capture_id: str):
        try:
            return self.library.get(capture_id)
        except (KeyError, LookupError) as exc:
            raise ServerError(404, f"id: no capture {capture_id!r}", "id") from exc
        except Exception as exc:
            if "no capture" in str(exc).lower() or "not found" in str(exc).lower():
                raise ServerError(404, f"id: no capture {capture_id!r}", "id") from exc
            raise

    def capture(self, capture_id: str) -> dict:
        return self._capture(capture_id).model_dump(mode="json")

    def stack_planes(self, capture_id: str) -> dict:
        """A stack's planes beside its fused image: how many, and each one's z (µm)."""
        rec = self._capture(capture_id)
        if not any(f.role == "planes" for f in rec.files):
            raise ServerError(404, f"capture {capture_id}: not a stack with its planes kept")
        z = ((rec.params or {}).get("params") or {}).get("z_um") or []
        return {"planes": len(z), "z_um": z}

    def plane_jpeg(self, capture_id: str, index: int, max_px: int = 1280) -> bytes:
        import cv2

        from retroscope.storage.ometiff import read_plane
        from retroscope.storage.tiles import encode_jpeg

        try:
            img = read_plane(self.capture_file(capture_id, "planes"), index)
        except IndexError as exc:
            raise ServerError(404, str(exc), "plane") from None
        h, w = img.shape[:2]
        s = min(1.0, max_px / max(h, w))
        if s < 1.0:
            img = cv2.resize(img, (max(1, int(w * s)), max(1, int(h * s))), interpolation=cv2.INTER_AREA)
        return encode_jpeg(img)

    def preview_jpeg(self, capture_id: str, max_px: int = 480) -> bytes:
        import cv2
        import numpy as np

        rec = self._capture(capture_id)
        img = self.library.read(capture_id, "poster" if rec.type == "video" else "main")
        if img.ndim == 4:  # a stack: the middle plane
            img = img[img.shape[0] // 2]
        if img.ndim == 3 and img.shape[0] in (1, 3) and img.shape[-1] not in (1, 3):
            img = np.moveaxis(img, 0, -1)
        if img.dtype != np.uint8:
            img = (img.astype(np.float64) / max(float(img.max()), 1.0) * 255).astype(np.uint8)
        h, w = img.shape[:2]
        s = min(1.0, max_px / max(h, w))
        if s < 1.0:
            img = cv2.resize(img, (max(1, int(w * s)), max(1, int(h * s))), interpolation=cv2.INTER_AREA)
        if img.ndim == 3 and img.shape[2] == 3:
            img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])
        return buf.tobytes()

    def tiles(self, capture_id: str):
        """The capture's tile pyramid (a video's: its poster's)."""
        from retroscope.storage.tiles import image_tiles

        rec = self._capture(capture_id)
        return image_tiles(self.capture_file(capture_id, "poster" if rec.type == "video" else "main"))

    def capture_tiles(self, capture_id: str) -> dict:
        """The tile pyramid of a capture: tile size and levels (0 = full resolution, each next one halved)."""
        rec = self._capture(capture_id)
        info = self.tiles(capture_id).info()
        return {**info, "um_per_px": rec.um_per_px}

    def capture_tile_jpeg(self, capture_id: str, level: int, col: int, row: int) -> bytes:
        from retroscope.storage.tiles import TileOutOfRange, encode_jpeg

        tiles = self.tiles(capture_id)
        try:
            return encode_jpeg(tiles.tile(level, col, row))
        except TileOutOfRange as exc:
            raise ServerError(404, str(exc), str(exc).split(":")[0]) from None

    def captures(self, **filters) -> dict:
        try:
            page = self.library.query(**filters)
        except ValueError as exc:
            raise ServerError(422, str(exc)) from None
        return {"total": page.total, "page": page.page, "page_size": page.page_size,
                "items": [r.model_dump(mode="json") for r in page.items],
                "all_tags": self.library.catalog.tags()}  # every tag in use, for the metadata form's choices

    def update_capture(self, client: str, capture_id: str, *, tags: list[str] | None = None,
                       slide: dict | None = None, name: str | None = None) -> dict:
        """Tags, name and slide metadata (only the slide fields given change) of a capture, in the catalog."""
        from pydantic import ValidationError

        from retroscope.storage.metadata import SlideInfo

        self._check_control(client)
        rec = self._capture(capture_id)
        cat = self.library.catalog
        new_slide = None
        if slide is not None:
            try:
                given = {k: (v.strip() or None) if isinstance(v, str) else v for k, v in slide.items()}  # "" clears
                new_slide = SlideInfo.model_validate({**rec.slide.model_dump(), **given})
            except ValidationError as exc:
                e = exc.errors()[0]
                field = "slide." + ".".join(str(p) for p in e["loc"])
                raise ServerError(422, f"{field}: {e['msg']}", field) from None
        if tags is not None:
            try:
                cat.set_tags(capture_id, tags)
            except ValueError as exc:
                raise ServerError(422, f"tags: {exc}", "tags") from None
        if name is not None:
            try:
                cat.set_name(capture_id, name)
            except ValueError as exc:
                raise ServerError(422, str(exc), "name") from None
        if new_slide is not None:
            cat.set_slide(capture_id, new_slide)
        out = self.capture(capture_id)
        self._events.capture_updated.emit({"id": capture_id})
        return out

    def delete_capture(self, client: str, capture_id: str) -> None:
        self._check_control(client)
        rec = self._capture(capture_id)
        self.library.catalog.delete(capture_id)
        for f in rec.files:
            try:
                self.library.abspath(f.path).unlink()
            except OSError:
                pass
        folder = _partial_scan_folder(rec)
        if folder is not None:
            shutil.rmtree(folder, ignore_errors=True)  # a partial scan's tiles go with it (nothing else shows them)


def _partial_scan_folder(rec) -> Path | None:
    """The scan folder of a partial scan's overview (a scan cut short), else None: only a folder that names this
    capture as its partial overview (its mark file), so no other folder is ever removed."""
    from retroscope.acquisition.scan import PARTIAL_MARK

    inner = (rec.params or {}).get("params")  # {"workflow": "scan", "params": {"folder", "partial", …}}
    if rec.type != "scan" or not isinstance(inner, dict) or not inner.get("partial") or not inner.get("folder"):
        return None
    folder = Path(inner["folder"])
    try:
        return folder if (folder / PARTIAL_MARK).read_text(encoding="utf-8").strip() == rec.id else None
    except OSError:
        return None


# --- routes ------------------------------------------------------------------------------------------------


class SlidePatch(Body):
    """Slide metadata for a teaching or pathology collection; a field given as null is cleared."""

    slide_id: Optional[str] = Field(None, max_length=200, description="label on the slide: case, block, level")
    specimen: Optional[str] = Field(None, max_length=200, description="tissue, organ or organism")
    stain: Optional[str] = Field(None, max_length=200, description="e.g. H&E, PAS, Gram")
    operator: Optional[str] = Field(None, max_length=200, description="who took it")
    notes: Optional[str] = Field(None, max_length=10_000, description="free text: findings, teaching points")


class CapturePatchBody(Body):
    tags: Optional[list[str]] = Field(None, max_length=100)
    slide: Optional[SlidePatch] = None  # only the fields given change
    name: Optional[str] = Field(None, min_length=1, max_length=500)


def capture_router(gallery: CaptureService) -> APIRouter:
    api = APIRouter(prefix="/api/v1")

    @api.get("/captures")
    def captures(type: Optional[str] = None, tag: list[str] = Query([]), slide_id: Optional[str] = None,
                 specimen: Optional[str] = Query(None, max_length=200), stain: Optional[str] = Query(None, max_length=200),
                 objective: Optional[str] = None, text: Optional[str] = Query(None, max_length=200),
                 sort: str = "-created", page: int = Query(1, ge=1, le=100000),
                 page_size: int = Query(50, ge=1, le=500)):
        if len(tag) > MAX_TAG_FILTERS:
            raise ServerError(422, f"tag: at most {MAX_TAG_FILTERS} tag filters (got {len(tag)})", "tag")
        return gallery.captures(type=type, tags=tag, slide_id=slide_id, specimen=specimen, stain=stain,
                                objective=objective, text=text, sort=sort, page=page, page_size=page_size)

    @api.get("/captures/{capture_id}")
    def capture(capture_id: str):
        return gallery.capture(capture_id)

    @api.get("/captures/{capture_id}/file")
    def capture_file(capture_id: str):
        path = gallery.capture_file(capture_id)
        return FileResponse(path, filename=path.name)

    @api.get("/captures/{capture_id}/preview.jpg")
    def capture_preview(capture_id: str, size: int = Query(480, ge=16, le=4096)):
        return Response(gallery.preview_jpeg(capture_id, size), media_type="image/jpeg")

    @api.get("/captures/{capture_id}/planes")
    def capture_planes(capture_id: str):
        return gallery.stack_planes(capture_id)

    @api.get("/captures/{capture_id}/planes/{index}.jpg")
    def capture_plane(capture_id: str, index: int = Path_(..., ge=0, le=10_000),
                      size: int = Query(1280, ge=16, le=8192)):
        return Response(gallery.plane_jpeg(capture_id, index, size), media_type="image/jpeg")

    @api.get("/captures/{capture_id}/tiles")
    def capture_tiles(capture_id: str):
        return gallery.capture_tiles(capture_id)

    @api.get("/captures/{capture_id}/tiles/{level}/{col}_{row}.jpg")
    def capture_tile(capture_id: str, level: int = Path_(..., ge=0, le=64), col: int = Path_(..., ge=0, le=10**6),
                     row: int = Path_(..., ge=0, le=10**6)):
        return Response(gallery.capture_tile_jpeg(capture_id, level, col, row), media_type="image/jpeg",
                        headers={"Cache-Control": "max-age=3600"})

    @api.patch("/captures/{capture_id}")
    def capture_patch(capture_id: str, body: CapturePatchBody, client: str = Depends(client_id)):
        if body.tags is None and body.slide is None and body.name is None:
            raise ServerError(422, "tags, slide, name: give at least one", "tags")
        return gallery.update_capture(client, capture_id, tags=body.tags, name=body.name,
                                      slide=None if body.slide is None else body.slide.model_dump(exclude_unset=True))

    @api.delete("/captures/{capture_id}", status_code=204)
    def capture_delete(capture_id: str, client: str = Depends(client_id)):
        gallery.delete_capture(client, capture_id)
        return Response(status_code=204)

    return api
