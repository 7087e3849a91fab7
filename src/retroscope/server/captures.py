"""The capture library as the server serves it: query, one capture, its file, preview and tile pyramid, its
catalog fields (tags, name, slide), deletion."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Callable

from retroscope.server.errors import ServerError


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

