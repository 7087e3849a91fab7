"""The `stitch` job: a scan folder stitched into a full-resolution pyramidal OME-TIFF mosaic, then cataloged.

The work is `retroscope.acquisition.scan.stitch_scan_folder` (registration, global solve, blending, the pyramid);
this job only runs it as a job (progress, cancel between phases) and puts the mosaic in the capture library
(type "scan", child of the scan's overview), so the gallery shows it and its tiles zoom. It reads files only:
it releases the hardware at once, so the stage and other jobs are free while it stitches.
"""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, Field, field_validator

from retroscope.jobs import Job, JobContext, JobParams, register_job


class StitchParams(JobParams):
    folder: Path = Field(..., description="the scan folder (the scan job's out)")
    grid: bool = Field(False, description="place the tiles at their stage positions only (no registration)")
    library: Path | None = None  # the capture library (the server fills it); None: the user data dir
    parent_id: str | None = Field(None, max_length=64, description="the scan's overview capture")
    tags: list[str] = Field(default_factory=list, max_length=100)

    @field_validator("folder", "library")
    @classmethod
    def _abs(cls, v):
        return None if v is None else Path(v).expanduser().absolute()


class StitchResult(BaseModel):
    capture_id: str
    mosaic: Path
    width: int
    height: int
    tiles: int
    unregistered: list[int]
    stitch_s: float
    mosaic_s: float


@register_job
class StitchJob(Job):
    kind = "stitch"
    Params = StitchParams
    Result = StitchResult

    request_fields = {"capture_id": "a scan's overview in the gallery: its scan folder is stitched"}

    @classmethod
    def fill_defaults(cls, params: dict, env) -> dict:
        """`capture_id`: a scan's overview in the gallery, whose folder is stitched (the mosaic its child)."""
        p = super().fill_defaults(params, env)
        cid = p.pop("capture_id", None)
        if cid is not None:
            if not isinstance(cid, str):
                raise ValueError("params.capture_id: must be a capture id (a string)")
            rec = env.capture(cid)
            folder = (rec.params.get("params") or {}).get("folder") if rec.type == "scan" else None
            if not folder:
                raise ValueError(f"params.capture_id: capture {cid} is not a scan overview (it has no scan folder)")
            p.setdefault("folder", folder)
            p.setdefault("parent_id", cid)
        p.setdefault("library", str(env.library_root))
        return p

    def run(self, ctx: JobContext, params: StitchParams) -> StitchResult:
        from retroscope.acquisition.scan import load_scan, scan_centre_um, stitch_scan_folder
        from retroscope.storage import CaptureLibrary, ObjectiveInfo, StagePosition

        ctx.release_hardware()  # files only
        meta, recs = load_scan(params.folder)  # ScanError naming the folder when it is none
        ctx.progress(0.0, f"stitching {params.folder.name}")
        res = stitch_scan_folder(params.folder, grid=params.grid,
                                 progress=lambda f, m: ctx.progress(0.97 * f, m))  # a cancel lands here
        x, y, z = scan_centre_um([r for r in recs if r.kept])  # the overview's position: one place for both
        library = CaptureLibrary(params.library, reconcile=False)
        try:
            obj = meta.get("objective")
            rec = library.add_existing(
                "scan", Path(res["mosaic"]), name=f"mosaic {params.folder.name}", um_per_px=float(meta["um_per_px"]),
                position=StagePosition(x_um=x, y_um=y, z_um=z), objective=ObjectiveInfo.from_name(obj) if obj else None,
                tags=params.tags, job_id=ctx.job_id, parent_id=params.parent_id,
                params={"workflow": "stitch", "params": {"folder": str(params.folder), "grid": params.grid,
                                                         "px_to_stage_um": res["px_to_stage_um"]}})
        finally:
            library.close()
        ctx.progress(1.0, f"mosaic {res['width']}×{res['height']} px")
        return StitchResult(capture_id=rec.id, mosaic=Path(res["mosaic"]), width=res["width"], height=res["height"],
                            tiles=res["tiles"], unregistered=res["unregistered"], stitch_s=res["stitch_s"],
                            mosaic_s=res["mosaic_s"])
