"""Deep Zoom (DZI) routes for the gallery's slide viewer (OpenSeadragon): a capture's pyramid as tiles.

`GET /api/v1/captures/{id}/slide.dzi` and `GET /api/v1/captures/{id}/slide_files/{level}/{col}_{row}.jpg`
(the file layout OpenSeadragon derives from the .dzi address). Tiles come from the pyramid's own levels
(`retroscope.storage.dzi`); nothing is decoded beyond the tile asked for.
"""

from __future__ import annotations

from fastapi import APIRouter, Path, Response

from retroscope.server.errors import ServerError


def dzi_router(gallery) -> APIRouter:
    """`gallery`: the server's `CaptureService`."""
    from retroscope.storage import dzi
    from retroscope.storage.tiles import TileOutOfRange, encode_jpeg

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
