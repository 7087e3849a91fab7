"""The routes only the virtual microscope has: its truth (for scoring: never read into a profile or default),
knobs turned by hand, and swapping the slide. On hardware they answer 404."""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter, Depends
from pydantic import Field, field_validator

from retroscope.server.bodies import Body, finite
from retroscope.server.clients import client_id
from retroscope.server.errors import ServerError


class SimService:
    def __init__(self, inst, control) -> None:
        self.inst = inst
        self._control = control

    def _sim(self, route: str):
        vm = self.inst.sim
        if vm is None:
            raise ServerError(404, f"/sim/{route} exists only on the virtual microscope")
        return vm

    def truth(self) -> dict:
        return self._sim("truth").truth_report()  # the simulator's own report: the server passes it on

    def frames(self, since_s: float) -> dict:
        """Where the stage truly was for each frame exposed since `since_s` (the frames' own timestamps)."""
        kept = list(self._sim("frames").frames_truth)
        return {"frames": [{"timestamp_s": t, "stage_um": {"x": x, "y": y, "z": z}} for t, x, y, z in kept
                           if t >= since_s]}

    def hand_move(self, client: str, dx_um: float, dy_um: float, dz_um: float) -> dict:
        """The virtual microscope's knobs turned by hand: the stage moves, the motors and counters do not."""
        vm = self._sim("hand_move")
        self._control.check_control(client)
        vm.stage.move_by_hand(dx_um, dy_um, dz_um)
        return self.truth()["stage_um"]

    def load_slide(self, client: str, kind: str) -> dict:
        """Another slide clipped onto the virtual stage (the tissue section or the stage micrometer), as a person
        swaps slides on a real one: the stage, its counters and the optics stay; the view is the new slide's."""
        vm = self._sim("slide")
        self._control.check_control(client)
        vm.load_slide({"kind": kind})
        self._control.watcher.reset()  # our own doing: the new picture is no hand move
        return {"slide": kind}


class SlideBody(Body):
    kind: Literal["tissue", "micrometer"] = Field(description="the H&E tissue section or the stage micrometer")


class HandMoveBody(Body):
    dx_um: float = Field(0.0, ge=-30000, le=30000)
    dy_um: float = Field(0.0, ge=-30000, le=30000)
    dz_um: float = Field(0.0, ge=-2000, le=2000)

    _f = field_validator("dx_um", "dy_um", "dz_um")(lambda cls, v: finite(v))


def sim_router(sim: SimService) -> APIRouter:
    api = APIRouter(prefix="/api/v1")

    @api.get("/sim/truth")
    def sim_truth():
        return sim.truth()

    @api.get("/sim/frames")
    def sim_frames(since_s: float = 0.0):
        """Sim only, for scoring: the true stage position of each frame exposed since `since_s` (its timestamp),
        the last 20,000 frames."""
        return sim.frames(since_s)

    @api.post("/sim/hand_move")
    def sim_hand_move(body: HandMoveBody, client: str = Depends(client_id)):
        """Sim only: someone turns the knobs (the stage moves without motor commands)."""
        return sim.hand_move(client, body.dx_um, body.dy_um, body.dz_um)

    @api.post("/sim/slide")
    def sim_slide(body: SlideBody, client: str = Depends(client_id)):
        """Sim only: swap the slide on the stage (tissue ↔ stage micrometer), as one would on a real stage."""
        return sim.load_slide(client, body.kind)

    return api
