"""The capture catalog: one SQLite database (WAL mode) listing every stored capture.

A row is only ever inserted after its files are complete on disk (written atomically), and a row with its
tags and files goes in one transaction, so after a crash the catalog can only lag behind the files, never
point at half a file. `CaptureLibrary.reconcile()` closes that lag (see there).

Paths inside the library root are stored relative to it, so a library folder can be moved as a whole.
"""

from __future__ import annotations

import json
import sqlite3
import threading
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from retroscope.storage.metadata import CAPTURE_TYPES, CaptureType, SlideInfo

SCHEMA_VERSION = 4  # 2: captures.specimen; 3: publications (the PACS outbox, storage.outbox); 4: frame_note
SORT_KEYS = {"created": "created_utc", "name": "name", "type": "type", "size": "file_bytes",
             "slide": "slide_id", "objective": "objective"}
MAX_PAGE_SIZE = 1000
FileRole = Literal["main", "raw", "planes", "fused", "poster"]  # poster: a video's still (preview)

_SCHEMA = """
CREATE TABLE IF NOT EXISTS captures (
    id TEXT PRIMARY KEY,
    type TEXT NOT NULL CHECK (type IN ('snapshot', 'stack', 'scan', 'timelapse', 'video')),
    created_utc TEXT NOT NULL,          -- ISO 8601, UTC, sortable as text
    name TEXT NOT NULL,
    path TEXT NOT NULL UNIQUE,          -- the main file, relative to the library root when inside it
    file_bytes INTEGER NOT NULL,        -- all files of the capture
    width INTEGER NOT NULL,
    height INTEGER NOT NULL,
    planes INTEGER NOT NULL DEFAULT 1,
    objective TEXT,
    magnification REAL,
    na REAL,
    um_per_px REAL,
    x_um REAL, y_um REAL, z_um REAL,
    frame_note TEXT NOT NULL DEFAULT '',  -- non-empty: the position is in an earlier frame (why), not re-expressed
    slide_id TEXT, specimen TEXT, stain TEXT, operator TEXT, notes TEXT,
    job_id TEXT,                        -- the job that made it
    parent_id TEXT,                     -- a capture this one belongs to (a tile of a scan, ...)
    params_json TEXT NOT NULL DEFAULT '{}',
    status TEXT NOT NULL DEFAULT 'ok' CHECK (status IN ('ok', 'missing'))
);
CREATE TABLE IF NOT EXISTS capture_tags (
    capture_id TEXT NOT NULL REFERENCES captures(id) ON DELETE CASCADE,
    tag TEXT NOT NULL,
    PRIMARY KEY (capture_id, tag)
);
CREATE TABLE IF NOT EXISTS capture_files (
    capture_id TEXT NOT NULL REFERENCES captures(id) ON DELETE CASCADE,
    role TEXT NOT NULL,
    path TEXT NOT NULL UNIQUE,
    bytes INTEGER NOT NULL,
    PRIMARY KEY (capture_id, role)
);
CREATE INDEX IF NOT EXISTS captures_created ON captures (created_utc);
CREATE INDEX IF NOT EXISTS captures_slide ON captures (slide_id);
CREATE INDEX IF NOT EXISTS captures_type ON captures (type, created_utc);
CREATE INDEX IF NOT EXISTS tags_tag ON capture_tags (tag);
""" + """
CREATE TABLE IF NOT EXISTS publications (
    capture_id TEXT PRIMARY KEY REFERENCES captures(id) ON DELETE CASCADE,
    state TEXT NOT NULL CHECK (state IN ('queued', 'sending', 'sent', 'failed')),
    pacs_url TEXT NOT NULL,             -- the DICOMweb root it goes to (never credentials)
    study_uid TEXT, series_uid TEXT,
    instances_total INTEGER NOT NULL DEFAULT 0,
    instances_sent INTEGER NOT NULL DEFAULT 0,
    attempts INTEGER NOT NULL DEFAULT 0,
    retry_utc TEXT,                     -- the next attempt after an outage
    last_error TEXT,                    -- the PACS's answer (or why it did not answer)
    queued_utc TEXT NOT NULL, updated_utc TEXT NOT NULL, sent_utc TEXT
);
CREATE TABLE IF NOT EXISTS publication_instances (
    capture_id TEXT NOT NULL REFERENCES publications(capture_id) ON DELETE CASCADE,
    sop_uid TEXT NOT NULL,
    file TEXT NOT NULL,                 -- the converted instance, relative to the library root
    stow_requests INTEGER NOT NULL DEFAULT 0,  -- how often it was sent (1 when all went well)
    sent_utc TEXT,
    PRIMARY KEY (capture_id, sop_uid)
);
"""


class CatalogError(RuntimeError):
    pass


def iso_utc(t: datetime) -> str:
    if t.tzinfo is None:
        t = t.replace(tzinfo=timezone.utc)
    return t.astimezone(timezone.utc).isoformat(timespec="microseconds").replace("+00:00", "Z")


def _parse_utc(s: str) -> datetime:
    return datetime.fromisoformat(s.replace("Z", "+00:00"))


class CaptureFile(BaseModel):
    model_config = ConfigDict(extra="forbid")
    role: FileRole
    path: str
    bytes: int = Field(..., ge=0)


class CaptureRecord(BaseModel):
    """One catalog row: a capture and its files."""

    model_config = ConfigDict(extra="forbid")

    id: str = Field(..., min_length=1, max_length=64)
    type: CaptureType
    created: datetime
    name: str
    path: str  # main file (relative to the library root when inside it)
    file_bytes: int = Field(0, ge=0)
    width: int = Field(..., ge=1)
    height: int = Field(..., ge=1)
    planes: int = Field(1, ge=1)
    objective: str | None = None
    magnification: float | None = None
    na: float | None = None
    um_per_px: float | None = None
    x_um: float | None = None
    y_um: float | None = None
    z_um: float | None = None
    frame_note: str = ""  # non-empty: the position belongs to an earlier frame of the stage (why)
    slide: SlideInfo = Field(default_factory=SlideInfo)
    tags: list[str] = Field(default_factory=list)
    job_id: str | None = None
    parent_id: str | None = None
    params: dict[str, Any] = Field(default_factory=dict)
    files: list[CaptureFile] = Field(default_factory=list)  # all files, the main one included
    status: Literal["ok", "missing"] = "ok"

    @field_validator("created")
    @classmethod
    def _utc(cls, v: datetime) -> datetime:
        return v.replace(tzinfo=timezone.utc) if v.tzinfo is None else v.astimezone(timezone.utc)

    @field_validator("tags")
    @classmethod
    def _tags(cls, v: list[str]) -> list[str]:
        out = []
        for t in v:
            t = t.strip()
            if not t:
                raise ValueError("a tag must not be empty")
            if len(t) > 100:
                raise ValueError(f"a tag must be at most 100 characters (got {len(t)})")
            if t not in out:
                out.append(t)
        return out


class Page(BaseModel):
    items: list[CaptureRecord]
    total: int  # matching rows, all pages
    page: int
    page_size: int

    @property
    def pages(self) -> int:
        return max(1, -(-self.total // self.page_size))


def _as_utc(v: datetime | str | None, field: str) -> str | None:
    if v is None:
        return None
    if isinstance(v, str):
        try:
            v = datetime.fromisoformat(v.replace("Z", "+00:00"))
        except ValueError:
            raise ValueError(f"{field}: {v!r} is not an ISO 8601 date or time (e.g. 2025-03-01 or "
                             "2025-03-01T14:30:00Z)") from None
    return iso_utc(v)


class Catalog:
    """The SQLite catalog. Thread-safe (one connection behind a lock); several processes may share the file."""

    def __init__(self, db_path: Path) -> None:
        self.path = Path(db_path)
        self._lock = threading.RLock()
        try:
            self._db = sqlite3.connect(self.path, timeout=30.0, check_same_thread=False, isolation_level=None)
            self._db.row_factory = sqlite3.Row
            mode = self._db.execute("PRAGMA journal_mode=WAL").fetchone()[0]
            if mode.lower() != "wal":
                raise CatalogError(f"catalog {self.path}: the file system does not support WAL mode (got {mode})")
            self._db.execute("PRAGMA synchronous=FULL")  # a committed row survives a power cut, not only a crash
            self._db.execute("PRAGMA foreign_keys=ON")
            self._db.execute("PRAGMA busy_timeout=30000")
            with self._tx():
                version = self._db.execute("PRAGMA user_version").fetchone()[0]
                if version > SCHEMA_VERSION:
                    raise CatalogError(f"catalog {self.path} has schema version {version}; this RetroScope "
                                       f"knows up to {SCHEMA_VERSION} (update RetroScope)")
                if version == 0:
                    for statement in _SCHEMA.split(";"):
                        if statement.strip():
                            self._db.execute(statement)
                    self._db.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
                elif version < SCHEMA_VERSION:
                    have = {r[1] for r in self._db.execute("PRAGMA table_info(captures)")}
                    for column, decl in (("specimen", "TEXT"),  # 2: the slide's specimen
                                         ("frame_note", "TEXT NOT NULL DEFAULT ''")):  # 4: positions follow the frame
                        if column not in have:
                            self._db.execute(f"ALTER TABLE captures ADD COLUMN {column} {decl}")
                    for statement in _SCHEMA.split(";"):  # new tables (IF NOT EXISTS): the PACS outbox
                        if statement.strip():
                            self._db.execute(statement)
                    self._db.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
        except sqlite3.DatabaseError as e:
            raise CatalogError(f"catalog {self.path}: {e}") from e

    # -- transactions ---------------------------------------------------------------------------------

    class _Tx:
        def __init__(self, cat: "Catalog") -> None:
            self.cat = cat

        def __enter__(self):
            self.cat._lock.acquire()
            try:
                self.cat._db.execute("BEGIN IMMEDIATE")
            except BaseException:
                self.cat._lock.release()
                raise
            return self.cat._db

        def __exit__(self, exc_type, exc, tb):
            try:
                self.cat._db.execute("COMMIT" if exc_type is None else "ROLLBACK")
            finally:
                self.cat._lock.release()
            return False

    def _tx(self) -> "Catalog._Tx":
        return Catalog._Tx(self)

    def transaction(self) -> "Catalog._Tx":
        """`with catalog.transaction() as db:` one write transaction (for a module owning its own table)."""
        return self._tx()

    def fetch(self, sql: str, args: Iterable[Any] = ()) -> list[sqlite3.Row]:
        """Rows of one read query."""
        with self._lock:
            return self._db.execute(sql, list(args)).fetchall()

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def __enter__(self) -> "Catalog":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- writing --------------------------------------------------------------------------------------

    def add(self, rec: CaptureRecord, hook=None) -> bool:
        """Insert a capture with its tags and files in one transaction. False if that id is already there
        (the same capture adopted meanwhile by a reconcile: adding is idempotent)."""
        s = rec.slide
        main_pos = (rec.x_um, rec.y_um, rec.z_um)
        with self._tx() as db:
            cur = db.execute(
                "INSERT INTO captures (id, type, created_utc, name, path, file_bytes, width, height, planes, "
                "objective, magnification, na, um_per_px, x_um, y_um, z_um, slide_id, specimen, stain, operator, "
                "notes, job_id, parent_id, params_json, status) "
                "VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?) ON CONFLICT(id) DO NOTHING",
                (rec.id, rec.type, iso_utc(rec.created), rec.name, rec.path, rec.file_bytes, rec.width,
                 rec.height, rec.planes, rec.objective, rec.magnification, rec.na, rec.um_per_px, *main_pos,
                 s.slide_id, s.specimen, s.stain, s.operator, s.notes, rec.job_id, rec.parent_id,
                 json.dumps(rec.params, sort_keys=True, default=str), rec.status))
            if cur.rowcount == 0:
                return False
            if hook is not None:
                hook("row-partial")  # tests: a crash here must leave no trace of the row
            db.executemany("INSERT INTO capture_tags (capture_id, tag) VALUES (?, ?)",
                           [(rec.id, t) for t in rec.tags])
            db.executemany("INSERT INTO capture_files (capture_id, role, path, bytes) VALUES (?, ?, ?, ?)",
                           [(rec.id, f.role, f.path, f.bytes) for f in rec.files])
        return True

    def set_status(self, capture_id: str, status: Literal["ok", "missing"]) -> None:
        with self._tx() as db:
            db.execute("UPDATE captures SET status = ? WHERE id = ?", (status, capture_id))

    def set_tags(self, capture_id: str, tags: Iterable[str]) -> None:
        tags = CaptureRecord._tags(list(tags))
        with self._tx() as db:
            if db.execute("SELECT 1 FROM captures WHERE id = ?", (capture_id,)).fetchone() is None:
                raise KeyError(f"no capture with id {capture_id!r}")
            db.execute("DELETE FROM capture_tags WHERE capture_id = ?", (capture_id,))
            db.executemany("INSERT INTO capture_tags (capture_id, tag) VALUES (?, ?)",
                           [(capture_id, t) for t in tags])

    def set_slide(self, capture_id: str, slide: SlideInfo) -> None:
        """Replace the slide metadata of a capture (the catalog's copy: the file keeps what it was taken with)."""
        with self._tx() as db:
            cur = db.execute("UPDATE captures SET slide_id = ?, specimen = ?, stain = ?, operator = ?, notes = ? "
                             "WHERE id = ?", (slide.slide_id, slide.specimen, slide.stain, slide.operator,
                                              slide.notes, capture_id))
            if cur.rowcount == 0:
                raise KeyError(f"no capture with id {capture_id!r}")

    def set_name(self, capture_id: str, name: str) -> None:
        if not name.strip():
            raise ValueError("name: must not be empty")
        with self._tx() as db:
            if db.execute("UPDATE captures SET name = ? WHERE id = ?", (name.strip(), capture_id)).rowcount == 0:
                raise KeyError(f"no capture with id {capture_id!r}")

    def reexpress_positions(self, scale: dict[str, float], offset_um: dict[str, float]) -> int:
        """The stage's frame changed: every position still in the current frame becomes `x × scale − offset`
        (per axis; missing: 1 and 0), a scan overview's map to the stage with it. Returns the captures changed."""
        sx, sy, sz = (float(scale.get(a, 1.0)) for a in "xyz")
        ox, oy, oz = (float(offset_um.get(a, 0.0)) for a in "xyz")
        with self._tx() as db:
            n = db.execute("UPDATE captures SET x_um = x_um * ? - ?, y_um = y_um * ? - ?, z_um = z_um * ? - ? "
                           "WHERE frame_note = '' AND (x_um IS NOT NULL OR z_um IS NOT NULL)",
                           (sx, ox, sy, oy, sz, oz)).rowcount
            for r in db.execute("SELECT id, params_json FROM captures WHERE frame_note = '' AND "
                                "params_json LIKE '%px_to_stage_um%'").fetchall():
                params = json.loads(r["params_json"])
                workflow = params.get("params")  # the workflow's own params (the library's layout)
                m = workflow.get("px_to_stage_um") if isinstance(workflow, dict) else None
                if not m:
                    continue
                workflow["px_to_stage_um"] = [[row[0] * k, row[1] * k, row[2] * k - o]
                                              for row, k, o in ((m[0], sx, ox), (m[1], sy, oy))]
                db.execute("UPDATE captures SET params_json = ? WHERE id = ?",
                           (json.dumps(params, sort_keys=True, default=str), r["id"]))
        return n

    def flag_positions(self, note: str) -> int:
        """The frame shifted by an unknown amount: every position still in the current frame is flagged with
        why (`note`); re-expressing cannot follow it. Returns the captures flagged."""
        if not note.strip():
            raise ValueError("note: must say why the positions are flagged")
        with self._tx() as db:
            return db.execute("UPDATE captures SET frame_note = ? WHERE frame_note = '' AND x_um IS NOT NULL",
                              (note.strip(),)).rowcount

    def delete(self, capture_id: str) -> None:
        """Forget a capture (its files are the caller's business)."""
        with self._tx() as db:
            db.execute("DELETE FROM captures WHERE id = ?", (capture_id,))

    # -- reading --------------------------------------------------------------------------------------

    def _records(self, rows: list[sqlite3.Row]) -> list[CaptureRecord]:
        if not rows:
            return []
        ids = [r["id"] for r in rows]
        marks = ",".join("?" * len(ids))
        tags: dict[str, list[str]] = {i: [] for i in ids}
        files: dict[str, list[CaptureFile]] = {i: [] for i in ids}
        for t in self._db.execute(f"SELECT capture_id, tag FROM capture_tags WHERE capture_id IN ({marks}) "
                                  "ORDER BY rowid", ids):
            tags[t[0]].append(t[1])
        for f in self._db.execute(f"SELECT capture_id, role, path, bytes FROM capture_files "
                                  f"WHERE capture_id IN ({marks}) ORDER BY rowid", ids):
            files[f[0]].append(CaptureFile(role=f[1], path=f[2], bytes=f[3]))
        out = []
        for r in rows:
            out.append(CaptureRecord(
                id=r["id"], type=r["type"], created=_parse_utc(r["created_utc"]), name=r["name"], path=r["path"],
                file_bytes=r["file_bytes"], width=r["width"], height=r["height"], planes=r["planes"],
                objective=r["objective"], magnification=r["magnification"], na=r["na"],
                um_per_px=r["um_per_px"], x_um=r["x_um"], y_um=r["y_um"], z_um=r["z_um"],
                frame_note=r["frame_note"], slide=SlideInfo(slide_id=r["slide_id"], specimen=r["specimen"], stain=r["stain"],
                                operator=r["operator"], notes=r["notes"]),
                tags=tags[r["id"]], job_id=r["job_id"], parent_id=r["parent_id"],
                params=json.loads(r["params_json"]), files=files[r["id"]], status=r["status"]))
        return out

    def get(self, capture_id: str) -> CaptureRecord:
        with self._lock:
            rows = self._db.execute("SELECT * FROM captures WHERE id = ?", (capture_id,)).fetchall()
            recs = self._records(rows)
        if not recs:
            raise KeyError(f"no capture with id {capture_id!r}")
        return recs[0]

    def all_files(self) -> list[tuple[str, str, str]]:
        """(capture id, role, path) of every file the catalog knows."""
        with self._lock:
            rows = self._db.execute("SELECT capture_id, role, path FROM capture_files "
                                    "UNION SELECT id, 'main', path FROM captures").fetchall()
        return [(r[0], r[1], r[2]) for r in rows]

    def ids(self) -> list[str]:
        with self._lock:
            return [r[0] for r in self._db.execute("SELECT id FROM captures ORDER BY created_utc")]

    def count(self) -> int:
        with self._lock:
            return self._db.execute("SELECT COUNT(*) FROM captures").fetchone()[0]

    def tags(self) -> dict[str, int]:
        """Every tag in use with its number of captures."""
        with self._lock:
            return {r[0]: r[1] for r in self._db.execute(
                "SELECT tag, COUNT(*) FROM capture_tags GROUP BY tag ORDER BY tag")}

    def query(self, *, type: str | Iterable[str] | None = None, tags: Iterable[str] = (),
              slide_id: str | None = None, specimen: str | None = None, stain: str | None = None,
              objective: str | None = None, job_id: str | None = None,
              parent_id: str | None = None, status: str | None = None, ids: Iterable[str] | None = None,
              since: datetime | str | None = None, until: datetime | str | None = None,
              text: str | None = None, sort: str = "-created", page: int = 1,
              page_size: int = 50) -> Page:
        """Gallery query. Filters combine with AND; `tags` must all be present; `since` ≤ created < `until`;
        `text` searches name, notes, slide id, specimen and stain. `sort` is a key of `SORT_KEYS`, `-` in front for descending."""
        where: list[str] = []
        args: list[Any] = []
        if type is not None:
            types = [type] if isinstance(type, str) else list(type)
            for t in types:
                if t not in CAPTURE_TYPES:
                    raise ValueError(f"type: {t!r} is not one of {', '.join(CAPTURE_TYPES)}")
            where.append(f"type IN ({','.join('?' * len(types))})")
            args += types
        for tag in tags:
            where.append("EXISTS (SELECT 1 FROM capture_tags t WHERE t.capture_id = captures.id AND t.tag = ?)")
            args.append(tag)
        for col, val in (("slide_id", slide_id), ("specimen", specimen), ("stain", stain),
                         ("objective", objective), ("job_id", job_id),
                         ("parent_id", parent_id), ("status", status)):
            if val is not None:
                where.append(f"{col} = ?")
                args.append(val)
        if status is not None and status not in ("ok", "missing"):
            raise ValueError(f"status: {status!r} is not one of ok, missing")
        if ids is not None:
            ids = list(ids)
            where.append(f"id IN ({','.join('?' * len(ids))})" if ids else "0")
            args += ids
        s, u = _as_utc(since, "since"), _as_utc(until, "until")
        if s is not None:
            where.append("created_utc >= ?")
            args.append(s)
        if u is not None:
            where.append("created_utc < ?")
            args.append(u)
        if text:
            cols = ("name", "notes", "slide_id", "specimen", "stain")
            where.append("(" + " OR ".join(f"{c} LIKE ? ESCAPE '\\'" for c in cols) + ")")
            pat = "%" + text.replace("\\", "\\\\").replace("%", "\\%").replace("_", "\\_") + "%"
            args += [pat] * len(cols)
        key = sort.lstrip("-")
        if key not in SORT_KEYS:
            raise ValueError(f"sort: {sort!r} is not one of {', '.join(SORT_KEYS)} (prefix - for descending)")
        if isinstance(page, bool) or not isinstance(page, int) or page < 1:
            raise ValueError(f"page: must be an integer >= 1 (got {page!r})")
        if isinstance(page_size, bool) or not isinstance(page_size, int) or not 1 <= page_size <= MAX_PAGE_SIZE:
            raise ValueError(f"page_size: must be an integer in [1, {MAX_PAGE_SIZE}] (got {page_size!r})")
        direction = "DESC" if sort.startswith("-") else "ASC"
        clause = (" WHERE " + " AND ".join(where)) if where else ""
        order = f" ORDER BY {SORT_KEYS[key]} {direction}, created_utc {direction}, id {direction}"
        with self._lock:
            total = self._db.execute(f"SELECT COUNT(*) FROM captures{clause}", args).fetchone()[0]
            rows = self._db.execute(f"SELECT * FROM captures{clause}{order} LIMIT ? OFFSET ?",
                                    [*args, page_size, (page - 1) * page_size]).fetchall()
            items = self._records(rows)
        return Page(items=items, total=total, page=page, page_size=page_size)
