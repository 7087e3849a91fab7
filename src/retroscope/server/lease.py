"""The control lease: while a client holds it, only that client moves the stage, starts or ends jobs and
changes settings. The holder is a public id (`retroscope.server.clients`): one only a request carrying the
holder's secret gets, so knowing the id is not enough. The lease is kept in the config dir (`lease.json`,
public ids only), so a restart leaves it with its holder instead of handing it to whoever asks first.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path

from retroscope.atomic import write_bytes_atomic
from retroscope.server.errors import ServerError

log = logging.getLogger(__name__)

LEASE_FILE = "lease.json"


class LeaseService:
    def __init__(self, config_dir: Path, events) -> None:
        self._path = Path(config_dir) / LEASE_FILE
        self._events = events
        self._lock = threading.Lock()
        self._lease: dict | None = self._load()

    def _load(self) -> dict | None:
        try:
            data = json.loads(self._path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            return None
        except (OSError, ValueError) as exc:
            log.warning("the stored control lease %s is unreadable (%s): nobody holds the lease", self._path, exc)
            return None
        if isinstance(data, dict) and isinstance(data.get("client"), str) and data["client"].startswith("c-"):
            return {"client": data["client"], "name": str(data.get("name") or data["client"]),
                    "since_s": float(data.get("since_s") or time.time())}
        return None

    def _store(self) -> None:
        try:
            if self._lease is None:
                self._path.unlink(missing_ok=True)
            else:
                self._path.parent.mkdir(parents=True, exist_ok=True)
                write_bytes_atomic(self._path, json.dumps(self._lease).encode("utf-8"))
        except OSError as exc:  # a full disk: the lease holds in memory, a restart would lose it
            log.warning("the control lease was not stored (%s): a restart frees it", exc)

    @property
    def lease(self) -> dict | None:
        cur = self._lease
        return dict(cur) if cur else None

    def _held_by_other(self, client: str) -> dict | None:
        cur = self._lease
        return cur if cur is not None and cur["client"] != client else None

    def take(self, client: str, name: str | None, take_over: bool) -> dict:
        if not client.startswith("c-"):
            raise ServerError(403, "the lease goes to a client with a secret (POST /api/v1/lease without one "
                                   "issues it)")
        with self._lock:
            cur = self._held_by_other(client)
            if cur is not None and not take_over:
                raise ServerError(409, f"the control lease is held by {cur['name']!r} (client {cur['client']}); "
                                       "send take_over: true to take it over")
            self._lease = {"client": client, "name": name or client, "since_s": time.time()}
            self._store()
            lease = dict(self._lease)
        if cur is not None:
            log.warning("control lease taken over by %s (%r) from %s (%r)", client, lease["name"], cur["client"],
                        cur["name"])
        self._events.lease.emit({"lease": lease})
        return lease

    def release(self, client: str) -> None:
        with self._lock:
            if self._lease is None:
                return
            cur = self._held_by_other(client)
            if cur is not None:
                raise ServerError(409, f"the control lease is held by {cur['name']!r} (client {cur['client']}), "
                                       "not by you")
            self._lease = None
            self._store()
        self._events.lease.emit({"lease": None})

    def check(self, client: str) -> None:
        """409 naming the lease unless `client` may act: it holds the lease, or nobody does."""
        cur = self._held_by_other(client)
        if cur is not None:
            raise ServerError(409, f"the control lease is held by {cur['name']!r} (client {cur['client']}); "
                                   "only it may move or start jobs (take it over with POST /api/v1/lease)")
