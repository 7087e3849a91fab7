"""`retroscope bench publish`: a 10 × 10-tile slide at 10x as DICOM WSI, published to a real Orthanc.

The slide: a mosaic the size a `rows × cols` scan at 10x stitches to (1280 × 720 tiles, 15 % overlap:
11 072 × 6 228 px for 10 × 10) of the virtual microscope's H&E specimen at the nominal 10x pixel size, written
by the stitcher's own pyramid writer (`write_pyramid_strips`, zlib, 512 px tiles) and cataloged as a stitch.
(Rendering it from the specimen, not scanning it, keeps the simulator's truth out of the set-up; the scan and
stitch are `bench stitch`'s subject.)

- `ometiff_s`: writing that pyramidal OME-TIFF from the pixels in memory; `convert_s`: `storage.dicom.to_dicom`
  of the same slide (`convert_ratio` = convert_s / ometiff_s; target ≤ 1.5).
- `send_s`, `bytes`, `frames`: the outbox's publish of the converted series (STOW-RS per instance, QIDO checks).
- `roundtrip_max_abs_diff`, `roundtrip_mean_abs_diff`: every frame of levels 0 and 1 fetched back with WADO-RS,
  decoded and compared with the OME-TIFF's pixels (JPEG at quality 90).
- `retries_after_outage`, `outage_s`: a rescan of the slide published while Orthanc is stopped for `outage_s`
  right after its first instance arrived; attempts after the first; `lost` = instances not in the PACS after.
- `duplicates`: instances sent more than once, over every publish here, the lab's included (must be 0).
- `lab`: `instruments` (each its own library and outbox, in its own thread) publishing 3 slides each at once
  (the same 3 teaching slides: 3 studies, one series per instrument and slide): `lab_total_s`, `duplicates`,
  `studies`, `series_in_pacs` (as QIDO-RS lists them); `lab_total_s` also at the top level.
"""

from __future__ import annotations

import json
import shutil
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

TILE_W, TILE_H, OVERLAP = 1280, 720, 0.15  # the reference camera's full mode, the scan's default overlap
UM_PER_PX_10X = 0.55  # nominal: ~5.5 µm sensor pixels behind a 10x objective (the bench's slide scale)
FRAMES_PER_REQUEST = 64


def mosaic_size(rows: int, cols: int) -> tuple[int, int]:
    return (round(TILE_W * (1 + (1 - OVERLAP) * (cols - 1))), round(TILE_H * (1 + (1 - OVERLAP) * (rows - 1))))


def _specimen_pixels(width: int, height: int, seed: int = 7) -> np.ndarray:
    from retroscope.sim.config import load_sim_config
    from retroscope.sim.specimen import TileCache, make_specimen

    cache = TileCache(make_specimen(load_sim_config().specimen, seed))
    img = cache.region(UM_PER_PX_10X, 0, 0, 0, width, height)
    if img.dtype != np.uint8:
        img = np.clip(np.asarray(img, np.float32) * 235.0, 0, 255).astype(np.uint8)
    return img


def _catalog_slide(library, path: Path, slide_id: str, operator: str, name: str):
    from retroscope.storage import ObjectiveInfo, SlideInfo

    return library.add_existing(
        "scan", path, name=name, um_per_px=UM_PER_PX_10X, objective=ObjectiveInfo(name="10x", magnification=10, na=0.25),
        slide=SlideInfo(slide_id=slide_id, stain="H&E", specimen="colon", operator=operator),
        params={"workflow": "stitch", "params": {"folder": str(path.parent), "grid": False, "bench": True}})


def _write_ometiff(path: Path, img: np.ndarray) -> float:
    from retroscope.storage import ImageMeta, ObjectiveInfo
    from retroscope.storage.mosaic import write_pyramid_strips

    meta = ImageMeta(name=path.stem, um_per_px=UM_PER_PX_10X, workflow="scan",
                     objective=ObjectiveInfo(name="10x", magnification=10, na=0.25))
    path.parent.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    write_pyramid_strips(path, img.shape[1], img.shape[0], lambda y0, n: img[y0:y0 + n], meta)
    return time.perf_counter() - t


def roundtrip(pacs_cfg, pub, ome_path: Path, levels=(0, 1)) -> tuple[float, float]:
    """(max, mean) |WADO-RS frame − OME-TIFF pixel| over every frame of `levels`."""
    import cv2
    import tifffile

    from retroscope.storage.dicomweb import DicomWebClient, tag_value

    mx, total, count = 0.0, 0.0, 0
    with DicomWebClient(pacs_cfg) as c, tifffile.TiffFile(ome_path) as tif:
        meta = c.series_metadata(pub.study_uid, pub.series_uid)
        by_width = sorted(meta, key=lambda ds: -int(tag_value(ds, "00480006", 0)))
        for k in levels:
            ours = tif.series[0].levels[k].asarray()
            ds = by_width[k]
            w, h, t = int(tag_value(ds, "00480006")), int(tag_value(ds, "00480007")), int(tag_value(ds, "00280011"))
            assert (w, h) == (ours.shape[1], ours.shape[0]), ((w, h), ours.shape)
            cols, rows = -(-w // t), -(-h // t)
            n = cols * rows
            for start in range(1, n + 1, FRAMES_PER_REQUEST):
                nums = list(range(start, min(n, start + FRAMES_PER_REQUEST - 1) + 1))
                for num, data in zip(nums, c.frames(pub.study_uid, pub.series_uid, tag_value(ds, "00080018"), nums)):
                    r, col = divmod(num - 1, cols)
                    tile = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR),
                                        cv2.COLOR_BGR2RGB)
                    ref = ours[r * t:(r + 1) * t, col * t:(col + 1) * t, :3]
                    d = np.abs(tile[:ref.shape[0], :ref.shape[1]].astype(np.int16) - ref.astype(np.int16))
                    mx = max(mx, float(d.max()))
                    total += float(d.sum())
                    count += d.size
    return mx, total / max(1, count)


def run_bench(rows: int = 10, cols: int = 10, *, outage_s: float = 20.0, lab: int = 3, work: Path | None = None,
              progress=lambda f, m: None) -> dict:
    from retroscope.bench.orthanc import PASSWORD, USER, OrthancMissing, OrthancServer
    from retroscope.storage import CaptureLibrary
    from retroscope.storage.dicom import to_dicom
    from retroscope.storage.dicomweb import DicomWebClient, PacsConfig
    from retroscope.storage.outbox import Outbox

    own = work is None
    work = Path(work) if work is not None else Path(tempfile.mkdtemp(prefix="retroscope-bench-publish-"))
    try:
        orthanc = OrthancServer(work / "orthanc")
    except OrthancMissing as e:
        raise RuntimeError(str(e)) from None
    out: dict = {}
    try:
        orthanc.start()
        pacs = PacsConfig(url=orthanc.dicomweb, username=USER, password=PASSWORD, station_name="bench")
        w, h = mosaic_size(rows, cols)
        progress(0.02, f"rendering a {w}×{h} px slide")
        img = _specimen_pixels(w, h)
        lib = CaptureLibrary(work / "lib")
        try:
            ome = work / "scans" / "slide" / "mosaic.ome.tif"
            progress(0.1, "writing the pyramidal OME-TIFF")
            ometiff_s = _write_ometiff(ome, img)
            rec = _catalog_slide(lib, ome, "BENCH-1", "bench", f"mosaic {rows}x{cols}")
            progress(0.2, "converting to DICOM WSI")
            t = time.perf_counter()
            series = to_dicom(rec, ome, work / "convert-timing", station_name="bench")
            convert_s = time.perf_counter() - t
            series_bytes = series.bytes
            shutil.rmtree(work / "convert-timing")
            outbox = Outbox(lib)
            outbox.enqueue(rec.id, pacs)
            outbox.prepare(rec.id, pacs.station_name, lambda f, m: None)  # converted again into the outbox
            progress(0.35, "publishing")
            t = time.perf_counter()
            pub = outbox.publish(rec.id, pacs)
            send_s = time.perf_counter() - t
            if pub.state != "sent":
                raise RuntimeError(f"publish ended {pub.state}: {pub.last_error}")
            progress(0.45, "reading it back (WADO-RS)")
            rt_max, rt_mean = roundtrip(pacs, pub, ome)
            # the outage: a rescan of the same slide, Orthanc down for outage_s after its first instance
            progress(0.55, f"publishing through a {outage_s:.0f} s outage")
            rescan_path = work / "scans" / "rescan" / "mosaic.ome.tif"
            rescan_path.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(ome, rescan_path)
            rescan = _catalog_slide(lib, rescan_path, "BENCH-1", "bench", f"mosaic {rows}x{cols} rescan")
            timer: list[threading.Timer] = []

            def down(uid):
                if not timer:
                    orthanc.stop()
                    timer.append(threading.Timer(outage_s, orthanc.start))
                    timer[0].start()
            t = time.perf_counter()
            pub2 = outbox.publish(rescan.id, pacs, on_instance_sent=down)
            outage_total_s = time.perf_counter() - t
            if timer:
                timer[0].join()
            with DicomWebClient(pacs) as c:
                lost = pub2.instances_total - len(c.instances(pub2.study_uid, pub2.series_uid))
            out.update({
                "convert_s": round(convert_s, 2), "send_s": round(send_s, 2), "bytes": series_bytes,
                "frames": series.frames, "roundtrip_max_abs_diff": rt_max,
                "retries_after_outage": max(0, pub2.attempts - 1), "duplicates": pub.duplicates + pub2.duplicates,
                "roundtrip_mean_abs_diff": round(rt_mean, 3), "jpeg_quality": 90, "width": w, "height": h,
                "levels": len(series.levels), "instances": len(series.files), "ometiff_s": round(ometiff_s, 2),
                "convert_ratio": round(convert_s / ometiff_s, 2), "outage_s": outage_s,
                "outage_publish_s": round(outage_total_s, 2), "outage_state": pub2.state, "lost": lost,
                "study_uid": pub.study_uid, "same_study_after_rescan": pub2.study_uid == pub.study_uid})
        finally:
            lib.close()
        if lab:
            progress(0.7, f"a lab of {lab} instruments × 3 slides")
            out["lab"] = _lab(work, ome, pacs, lab, orthanc)
            out["lab_total_s"] = out["lab"]["lab_total_s"]
            out["duplicates"] += out["lab"]["duplicates"]
        progress(1.0, "done")
        return out
    finally:
        orthanc.stop()
        if own:
            shutil.rmtree(work, ignore_errors=True)


def _lab(work: Path, ome: Path, pacs, n: int, orthanc) -> dict:
    from retroscope.storage import CaptureLibrary
    from retroscope.storage.dicomweb import DicomWebClient
    from retroscope.storage.outbox import Outbox

    slides = ["TEACH-1", "TEACH-2", "TEACH-3"]
    libs, jobs = [], []
    for i in range(n):
        lib = CaptureLibrary(work / f"lab-{i}" / "lib")
        libs.append(lib)
        for s in slides:
            copy = work / f"lab-{i}" / "scans" / s / "mosaic.ome.tif"
            copy.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(ome, copy)
            jobs.append((lib, _catalog_slide(lib, copy, s, f"student {i + 1}", f"{s} by student {i + 1}").id))
    results: dict[str, object] = {}
    station = [pacs.model_copy(update={"station_name": f"bench {i + 1}"}) for i in range(n)]

    def instrument(i: int) -> None:
        outbox = Outbox(libs[i])
        for lib, cid in jobs:
            if lib is libs[i]:
                results[cid] = outbox.publish(cid, station[i])

    threads = [threading.Thread(target=instrument, args=(i,)) for i in range(n)]
    t = time.perf_counter()
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    total = time.perf_counter() - t
    for lib in libs:
        lib.close()
    pubs = list(results.values())
    with DicomWebClient(pacs) as c:
        rows = c.series(Modality="SM")
    lab_series = {r["0020000E"]["Value"][0] for r in rows} & {p.series_uid for p in pubs}
    lab_studies = {p.study_uid for p in pubs}
    return {"lab_total_s": round(total, 2), "duplicates": sum(p.duplicates for p in pubs),
            "instruments": n, "slides": len(pubs),
            "sent": sum(p.state == "sent" for p in pubs), "studies": len(lab_studies),
            "series_in_pacs": len(lab_series), "pacs_instances": orthanc.instance_count()}


def main() -> None:  # python -m retroscope.bench.publish: the JSON, for a quick look
    print(json.dumps(run_bench()))


if __name__ == "__main__":
    main()
