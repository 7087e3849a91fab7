"""The PACS outbox: publishing a slide as DICOM WSI survives a restart and a network that is down for hours.

State lives in the catalog (tables `publications` and `publication_instances`, one row per capture and per
SOP instance), so it is the library's, restart-safe, and shown per capture in the gallery:

    queued ──▶ sending ──▶ sent
       ▲          │
       └──────────┤  the PACS does not answer (or answers 5xx/408/429): back to queued, retry_utc set
                  └──▶ failed   the PACS refused (401, 403, 400 …; its answer kept) or the user cancelled

A publish converts the slide once (into `dicom/<capture id>/` in the library; the UIDs are derived from the
capture, see `storage.dicom`), records its instances, asks the PACS (QIDO-RS) which of them it already has,
and sends only the others, one STOW-RS request per instance, marking each as sent in the same breath. So a
resumed publish (after an outage, a crash, a restart, a cancel) never sends an instance twice, even one whose
acknowledgement was lost: the PACS's own answer to QIDO decides. `stow_requests` counts every request that
may have reached the PACS (a refused connection does not count), so a duplicate would show.

Back-off between attempts: `RETRY_FIRST_S`, doubled per failed attempt, capped at `RETRY_MAX_S`; attempts are
not limited (a district hospital's link may be down for a day).
"""

from __future__ import annotations

import logging
import shutil
import time
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Callable, Literal

from pydantic import BaseModel

from retroscope.storage.catalog import iso_utc
from retroscope.storage.dicom import check_slide, to_dicom
from retroscope.storage.dicomweb import DicomWebClient, PacsConfig, PacsError, PacsRefused, PacsUnreachable

log = logging.getLogger(__name__)

PublicationState = Literal["queued", "sending", "sent", "failed"]
DICOM_DIR = "dicom"  # converted series, inside the library root
RETRY_FIRST_S = 2.0
RETRY_MAX_S = 120.0


def retry_delay_s(attempts: int, first_s: float = RETRY_FIRST_S, max_s: float = RETRY_MAX_S) -> float:
    """Wait before attempt `attempts + 1` (attempts ≥ 1 failed so far)."""
    return min(max_s, first_s * 2 ** max(0, attempts - 1))


class Publication(BaseModel):
    capture_id: str
    state: PublicationState
    pacs_url: str
    study_uid: str | None = None
    series_uid: str | None = None
    instances_total: int = 0
    instances_sent: int = 0
    attempts: int = 0
    retry_utc: str | None = None
    last_error: str | None = None
    queued_utc: str
    updated_utc: str
    sent_utc: str | None = None
    stow_requests: int = 0  # over all its instances
    duplicates: int = 0  # instances sent more than once (must stay 0)


@dataclass
class Attempt:
    """How one publish attempt ended."""

    publication: Publication
    sent_now: int  # instances sent by this attempt
    retry_in_s: float | None = None  # set when the PACS did not answer: try again after this


class PublishCancelled(Exception):
    pass


def _now() -> str:
    return iso_utc(datetime.now(timezone.utc))


class Outbox:
    """The outbox of one capture library (its catalog holds the state)."""

    def __init__(self, library) -> None:
        self.library = library
        self.catalog = library.catalog

    # -- state ----------------------------------------------------------------------------------------

    def get(self, capture_id: str) -> Publication | None:
        rows = self.catalog.fetch(
            "SELECT p.*, COALESCE(SUM(i.stow_requests), 0) AS stow_requests, "
            "COALESCE(SUM(CASE WHEN i.stow_requests > 1 THEN 1 ELSE 0 END), 0) AS duplicates "
            "FROM publications p LEFT JOIN publication_instances i ON i.capture_id = p.capture_id "
            "WHERE p.capture_id = ? GROUP BY p.capture_id", (capture_id,))
        return Publication(**dict(rows[0])) if rows else None

    def states(self, capture_ids: list[str] | None = None) -> dict[str, Publication]:
        if capture_ids is not None and not capture_ids:
            return {}
        where, args = "", []
        if capture_ids is not None:
            where, args = f" WHERE p.capture_id IN ({','.join('?' * len(capture_ids))})", list(capture_ids)
        rows = self.catalog.fetch(
            "SELECT p.*, COALESCE(SUM(i.stow_requests), 0) AS stow_requests, "
            "COALESCE(SUM(CASE WHEN i.stow_requests > 1 THEN 1 ELSE 0 END), 0) AS duplicates "
            f"FROM publications p LEFT JOIN publication_instances i ON i.capture_id = p.capture_id{where} "
            "GROUP BY p.capture_id ORDER BY p.queued_utc", args)
        return {r["capture_id"]: Publication(**dict(r)) for r in rows}

    def pending(self) -> list[Publication]:
        """Publications still to send (queued, or left `sending` by a process that stopped): resume these."""
        return [p for p in self.states().values() if p.state in ("queued", "sending")]

    def _update(self, capture_id: str, **cols) -> None:
        cols["updated_utc"] = _now()
        sets = ", ".join(f"{k} = ?" for k in cols)
        with self.catalog.transaction() as db:
            db.execute(f"UPDATE publications SET {sets} WHERE capture_id = ?", [*cols.values(), capture_id])

    def enqueue(self, capture_id: str, pacs: PacsConfig) -> Publication:
        """Queue a capture for the PACS (`NotASlide` if it is none). A sent one stays sent (nothing twice);
        a failed one is queued again and resumes where it stopped."""
        rec = self.library.get(capture_id)
        check_slide(rec)
        now = _now()
        with self.catalog.transaction() as db:
            row = db.execute("SELECT state, pacs_url FROM publications WHERE capture_id = ?", (capture_id,)).fetchone()
            if row is None:
                db.execute("INSERT INTO publications (capture_id, state, pacs_url, queued_utc, updated_utc) "
                           "VALUES (?, 'queued', ?, ?, ?)", (capture_id, pacs.url, now, now))
            elif row["state"] == "sent" and row["pacs_url"] != pacs.url:  # another PACS: a new publication
                db.execute("DELETE FROM publication_instances WHERE capture_id = ?", (capture_id,))
                db.execute("UPDATE publications SET state = 'queued', pacs_url = ?, instances_sent = 0, attempts = 0, "
                           "retry_utc = NULL, last_error = NULL, queued_utc = ?, updated_utc = ?, sent_utc = NULL "
                           "WHERE capture_id = ?", (pacs.url, now, now, capture_id))
            elif row["state"] == "failed":
                db.execute("UPDATE publications SET state = 'queued', pacs_url = ?, retry_utc = NULL, "
                           "updated_utc = ? WHERE capture_id = ?", (pacs.url, now, capture_id))
        return self.get(capture_id)

    def forget(self, capture_id: str) -> None:
        with self.catalog.transaction() as db:
            db.execute("DELETE FROM publications WHERE capture_id = ?", (capture_id,))
        shutil.rmtree(self._series_dir(capture_id), ignore_errors=True)

    # -- sending --------------------------------------------------------------------------------------

    def _series_dir(self, capture_id: str) -> Path:
        return self.library.root / DICOM_DIR / capture_id

    def prepare(self, capture_id: str, station_name: str | None, progress) -> list[tuple[str, Path, int]]:
        """(sop uid, file, stow requests so far) of every instance: converted once, then read from the catalog."""
        rows = self.catalog.fetch("SELECT sop_uid, file, stow_requests FROM publication_instances "
                                  "WHERE capture_id = ? ORDER BY rowid", (capture_id,))
        if rows and all(self.library.abspath(r["file"]).exists() for r in rows):
            return [(r["sop_uid"], self.library.abspath(r["file"]), r["stow_requests"]) for r in rows]
        rec = self.library.get(capture_id)
        progress(0.0, "converting to DICOM WSI")
        folder = self._series_dir(capture_id)
        tmp = folder.with_name(folder.name + ".partial")
        series = to_dicom(rec, self.library.abspath(rec.path), tmp, station_name=station_name)
        if folder.exists():
            shutil.rmtree(folder)
        tmp.rename(folder)  # a crash mid-conversion leaves only .partial (converted again next time)
        files = [folder / p.name for p in series.files]
        known = {r["sop_uid"]: r["stow_requests"] for r in rows}  # UIDs are deterministic: counts carry over
        with self.catalog.transaction() as db:
            db.execute("DELETE FROM publication_instances WHERE capture_id = ?", (capture_id,))
            db.executemany("INSERT INTO publication_instances (capture_id, sop_uid, file, stow_requests) "
                           "VALUES (?, ?, ?, ?)", [(capture_id, uid, self.library.rel(f), known.get(uid, 0))
                                                   for uid, f in zip(series.sop_uids, files)])
            db.execute("UPDATE publications SET study_uid = ?, series_uid = ?, instances_total = ?, updated_utc = ? "
                       "WHERE capture_id = ?", (series.study_uid, series.series_uid, len(files), _now(), capture_id))
        return [(uid, f, known.get(uid, 0)) for uid, f in zip(series.sop_uids, files)]

    def attempt(self, capture_id: str, pacs: PacsConfig, *,
                progress: Callable[[float, str], None] = lambda f, m: None,
                check_cancelled: Callable[[], None] = lambda: None,
                on_instance_sent: Callable[[str], None] = lambda uid: None) -> Attempt:
        """One attempt to publish a queued capture. Returns how it ended; raises only for a cancel
        (`check_cancelled`'s exception; the publication is then failed with "cancelled") and for a bug."""
        pub = self.get(capture_id)
        if pub is None:
            pub = self.enqueue(capture_id, pacs)
        if pub.state == "sent":
            return Attempt(pub, 0)
        self._update(capture_id, state="sending", pacs_url=pacs.url, retry_utc=None)
        sent_now = 0
        try:
            instances = self.prepare(capture_id, pacs.station_name, progress)
            pub = self.get(capture_id)
            check_cancelled()
            with DicomWebClient(pacs) as client:
                progress(0.1, "asking the PACS what it has")
                have = client.instances(pub.study_uid, pub.series_uid)
                self._mark_present(capture_id, have)
                todo = [(uid, f) for uid, f, _ in instances if uid not in have]
                total = len(instances)
                done = total - len(todo)
                for uid, f in todo:
                    check_cancelled()
                    progress(0.1 + 0.9 * done / total, f"sending instance {done + 1} of {total}")
                    data = f.read_bytes()
                    with self.catalog.transaction() as db:  # counted before it goes: a lost answer still counts
                        db.execute("UPDATE publication_instances SET stow_requests = stow_requests + 1 "
                                   "WHERE capture_id = ? AND sop_uid = ?", (capture_id, uid))
                    try:
                        client.store(data, pub.study_uid)
                    except PacsUnreachable as e:
                        if not e.reached:  # never connected: this request did not go out
                            with self.catalog.transaction() as db:
                                db.execute("UPDATE publication_instances SET stow_requests = stow_requests - 1 "
                                           "WHERE capture_id = ? AND sop_uid = ?", (capture_id, uid))
                        raise
                    with self.catalog.transaction() as db:
                        db.execute("UPDATE publication_instances SET sent_utc = ? WHERE capture_id = ? AND sop_uid = ?",
                                   (_now(), capture_id, uid))
                        db.execute("UPDATE publications SET instances_sent = instances_sent + 1, updated_utc = ? "
                                   "WHERE capture_id = ?", (_now(), capture_id))
                    done += 1
                    sent_now += 1
                    on_instance_sent(uid)
                missing = {uid for uid, _, _ in instances} - client.instances(pub.study_uid, pub.series_uid)
                if missing:
                    raise PacsRefused(f"the PACS acknowledged but does not list {len(missing)} instance(s) "
                                      f"of the series (QIDO-RS)", None, "")
            now = _now()
            self._update(capture_id, state="sent", instances_sent=total, sent_utc=now, last_error=None,
                         attempts=pub.attempts + 1)
            progress(1.0, f"sent {total} instances")
            return Attempt(self.get(capture_id), sent_now)
        except (PacsUnreachable, PacsRefused) as e:
            attempts = (self.get(capture_id).attempts or 0) + 1
            if isinstance(e, PacsUnreachable) or e.retryable:
                delay = retry_delay_s(attempts)
                retry = iso_utc(datetime.now(timezone.utc) + timedelta(seconds=delay))
                self._update(capture_id, state="queued", attempts=attempts, retry_utc=retry, last_error=str(e))
                log.warning("publish %s: %s; retry %d in %.0f s", capture_id, e, attempts, delay)
                return Attempt(self.get(capture_id), sent_now, retry_in_s=delay)
            self._update(capture_id, state="failed", attempts=attempts, last_error=str(e))
            log.error("publish %s failed: %s", capture_id, e)
            return Attempt(self.get(capture_id), sent_now)
        except PacsError as e:
            self._update(capture_id, state="failed", last_error=str(e))
            return Attempt(self.get(capture_id), sent_now)
        except BaseException as e:
            cancelled = type(e).__name__ in ("JobCancelled", "PublishCancelled", "KeyboardInterrupt")
            why = "cancelled by the user; publish again to resume" if cancelled else f"{type(e).__name__}: {e}"
            self._update(capture_id, state="failed", last_error=why)
            raise

    def _mark_present(self, capture_id: str, have: set[str]) -> None:
        """Instances the PACS already lists count as sent (a resumed publish, an acknowledgement lost)."""
        if not have:
            return
        rows = self.catalog.fetch("SELECT sop_uid FROM publication_instances WHERE capture_id = ? AND sent_utc IS NULL",
                                  (capture_id,))
        found = [r["sop_uid"] for r in rows if r["sop_uid"] in have]
        if found:
            with self.catalog.transaction() as db:
                db.executemany("UPDATE publication_instances SET sent_utc = ? WHERE capture_id = ? AND sop_uid = ?",
                               [(_now(), capture_id, uid) for uid in found])
        n = self.catalog.fetch("SELECT COUNT(*) AS n FROM publication_instances WHERE capture_id = ? AND sent_utc "
                               "IS NOT NULL", (capture_id,))[0]["n"]
        self._update(capture_id, instances_sent=n)

    def publish(self, capture_id: str, pacs: PacsConfig, *, wait: Callable[[float], None] = time.sleep,
                progress: Callable[[float, str], None] = lambda f, m: None,
                check_cancelled: Callable[[], None] = lambda: None,
                on_instance_sent: Callable[[str], None] = lambda uid: None,
                max_attempts: int | None = None) -> Publication:
        """Attempt until sent or refused, waiting with back-off while the PACS does not answer (`wait`, e.g. a
        job's cancellable sleep). `max_attempts` (None: no limit) leaves it queued after that many."""
        n = 0
        while True:
            n += 1
            res = self.attempt(capture_id, pacs, progress=lambda f, m: progress(f, m),
                               check_cancelled=check_cancelled, on_instance_sent=on_instance_sent)
            if res.retry_in_s is None or (max_attempts is not None and n >= max_attempts):
                return res.publication
            progress(min(0.99, 0.1 + 0.9 * res.publication.instances_sent / max(1, res.publication.instances_total)),
                     f"the PACS does not answer; retry {res.publication.attempts + 1} in {res.retry_in_s:.0f} s "
                     f"({res.publication.last_error})")
            wait(res.retry_in_s)
