"""Calibration reports as the server serves them: the list, one report's JSON, its plots (the jobs write them
into the profile store's `reports/`). `report_router` holds the routes."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

from fastapi import APIRouter, Query
from fastapi.responses import FileResponse

from retroscope.server.errors import ServerError


class ReportService:
    def __init__(self, store) -> None:
        self.store = store

    def _report_dir(self, name: str) -> Path:
        import re

        if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]{0,200}", name):
            raise ServerError(404, f"name: no calibration report {name!r}", "name")
        folder = self.store.reports_dir / name
        if not (folder / "report.json").is_file():
            raise ServerError(404, f"name: no calibration report {name!r}", "name")
        return folder

    def calibration_reports(self, kind: str | None = None, objective: str | None = None, limit: int = 50) -> dict:

        items = []
        root = self.store.reports_dir
        folders = sorted((d for d in root.iterdir() if (d / "report.json").is_file()), reverse=True,
                         key=lambda d: d.stat().st_mtime) if root.is_dir() else []
        for d in folders:
            try:
                rep = json.loads((d / "report.json").read_text(encoding="utf-8"))
            except (OSError, ValueError):
                continue
            if (kind and rep.get("kind") != kind) or (objective and rep.get("objective") != objective):
                continue
            items.append({"name": d.name, "kind": rep.get("kind"), "objective": rep.get("objective"),
                          "when": rep.get("when"), "plots": rep.get("plots", [])})
            if len(items) >= limit:
                break
        return {"items": items}

    def calibration_report(self, name: str) -> dict:

        folder = self._report_dir(name)
        rep = json.loads((folder / "report.json").read_text(encoding="utf-8"))
        return {"name": name, **rep}

    def calibration_plot(self, name: str, plot: str) -> Path:
        folder = self._report_dir(name)
        rep = self.calibration_report(name)
        if f"{plot}.png" not in rep.get("plots", []):
            raise ServerError(404, f"plot: report {name!r} has no plot {plot!r} (has: "
                                   f"{', '.join(p.removesuffix('.png') for p in rep.get('plots', [])) or 'none'})",
                              "plot")
        return folder / f"{plot}.png"


def report_router(reports: ReportService) -> APIRouter:
    api = APIRouter(prefix="/api/v1")

    @api.get("/calibration/reports")
    def calibration_reports(kind: Optional[str] = Query(None, max_length=100),
                            objective: Optional[str] = Query(None, max_length=100),
                            limit: int = Query(50, ge=1, le=500)):
        return reports.calibration_reports(kind, objective, limit)

    @api.get("/calibration/reports/{name}")
    def calibration_report(name: str):
        return reports.calibration_report(name)

    @api.get("/calibration/reports/{name}/{plot}.png")
    def calibration_plot(name: str, plot: str):
        return FileResponse(reports.calibration_plot(name, plot), media_type="image/png")

    return api
