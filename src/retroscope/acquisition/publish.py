"""The `publish` job: a stitched slide to the configured PACS as DICOM WSI, through the library's outbox.

The work is `retroscope.storage.outbox.Outbox.publish` (convert once, ask the PACS what it has, send the rest
instance by instance, back off while the PACS does not answer). This job runs it with progress and cancel; it
reads files and the network only, so it lets go of the hardware at once. A cancel leaves the publication
`failed` ("cancelled"), and publishing again resumes where it stopped.
"""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, Field, field_validator

from retroscope.acquisition.jobs import Job, JobContext, JobParams, register_job


class PublishError(RuntimeError):
    pass


class PublishParams(JobParams):
    capture_id: str = Field(..., min_length=1, max_length=64, description="the stitched slide to publish")
    library: Path | None = None  # the capture library (the server fills it); None: the user data dir
    config_dir: Path | None = None  # where pacs.toml is (the server fills it); None: the user config dir
    max_attempts: int | None = Field(None, ge=1, le=1_000_000,
                                     description="give up (left queued) after this many attempts; none: keep trying")

    @field_validator("library", "config_dir")
    @classmethod
    def _abs(cls, v):
        return None if v is None else Path(v).expanduser().absolute()


class PublishResult(BaseModel):
    published_id: str  # the slide's capture id (not "capture_id": the job makes no new capture)
    state: str  # queued / sending / sent / failed (the publication's)
    pacs_url: str
    study_uid: str | None
    series_uid: str | None
    instances: int
    sent: int
    attempts: int
    last_error: str | None
    stow_requests: int
    duplicates: int


def pacs_config(config_dir: Path | None):
    from retroscope.motion.profiles import default_config_dir
    from retroscope.storage.dicomweb import load_pacs_config

    folder = config_dir or default_config_dir()
    cfg = load_pacs_config(folder)
    if cfg is None:
        raise PublishError(f"no PACS is configured: write {Path(folder) / 'pacs.toml'} with url (the DICOMweb root) "
                           "and, if the PACS needs them, username and password (docs/telepathology.md)")
    return cfg


@register_job
class PublishJob(Job):
    kind = "publish"
    Params = PublishParams
    Result = PublishResult

    def run(self, ctx: JobContext, params: PublishParams) -> PublishResult:
        from retroscope.storage import CaptureLibrary
        from retroscope.storage.outbox import Outbox

        ctx.release_hardware()  # files and the network only
        cfg = pacs_config(params.config_dir)
        library = CaptureLibrary(params.library, reconcile=False)
        try:
            outbox = Outbox(library)
            outbox.enqueue(params.capture_id, cfg)  # NotASlide: the job fails naming what the capture is
            top = [0.0]

            def progress(f: float, m: str) -> None:  # attempts restart at 0; the job's bar never goes back
                top[0] = max(top[0], f)
                ctx.progress(top[0], m)

            pub = outbox.publish(params.capture_id, cfg, wait=ctx.wait_wall, progress=progress,
                                 check_cancelled=ctx.check_cancelled, max_attempts=params.max_attempts)
        finally:
            library.close()
        if pub.state == "failed":
            raise PublishError(f"capture {pub.capture_id} was not published: {pub.last_error}")
        return PublishResult(published_id=pub.capture_id, state=pub.state, pacs_url=pub.pacs_url,
                             study_uid=pub.study_uid, series_uid=pub.series_uid, instances=pub.instances_total,
                             sent=pub.instances_sent, attempts=pub.attempts, last_error=pub.last_error,
                             stow_requests=pub.stow_requests, duplicates=pub.duplicates)
