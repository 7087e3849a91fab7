"""Deep Zoom (DZI) routes for the gallery's slide viewer (OpenSeadragon): a capture's pyramid as tiles.

`GET /api/v1/captures/{id}/slide.dzi` and `GET /api/v1/captures/{id}/slide_files/{level}/{col}_{row}.jpg`
(the file layout OpenSeadragon derives from the .dzi address). Tiles come from the pyramid's own levels
(`retroscope.storage.dzi`); nothing is decoded beyond the tile asked for. OpenSeadragon itself is served from
`web/vendor/openseadragon/` (put there by `make viewer` from npm, never committed): the server says so at start
when it is missing, and the gallery's viewer shows the same advice.
"""

from __future__ import annotations

import logging
from pathlib import Path as FilePath

from fastapi import APIRouter, Path, Response

from retroscope.server.errors import ServerError


VIEWER_JS = FilePath(__file__).parent / "web" / "vendor" / "openseadragon" / "openseadragon.min.js"
VIEWER_MISSING = (f"the slide viewer (OpenSeadragon) is not installed: {VIEWER_JS} is missing; run 'make viewer' "
                  "(or 'make install') in the checkout, which fetches it from npm")


def dzi_router(gallery) -> APIRouter:
    """`gallery`: the server's `CaptureService`."""
    from retroscope.storage import dzi
    from retroscope.storage.tiles import TileOutOfRange, encode_jpeg

    if not VIEWER_JS.exists():
        logging.getLogger("retroscope.server").warning(VIEWER_MISSING)
    router = APIRouter(prefix="/api/v1")

    @router.get("/captures/{capture_id}/slide.dzi")
    def slide_dzi(capture_id: str):
        return Response(dzi.descriptor(gallery.tiles(capture_id)), media_type="application/xml",
                        headers={"Cache-Control": "no-cache"})

    @router.get("/captures/{capture_id}/slide_files/{level}/{col}_{row}.jpg")
    def slide_tile(capture_id: str, level: int = Path(..., ge=0, le=64), col: int = Path(..., ge=0, le=10**6),
                   row: int = Path(..., ge=0, le=10**6)):
        try:
            data = encode_jpeg(dzi.tile(gallery.tiles(capture_id), level, col, row))
        except TileOutOfRange as exc:
            raise ServerError(404, str(exc), str(exc).split(":")[0]) from None
        return Response(data, media_type="image/jpeg", headers={"Cache-Control": "max-age=3600"})

    return router
