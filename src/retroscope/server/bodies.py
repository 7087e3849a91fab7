"""What every request body shares: unknown fields are refused, numbers are finite."""

from __future__ import annotations

import math

from pydantic import BaseModel, ConfigDict


class Body(BaseModel):
    model_config = ConfigDict(extra="forbid")


def finite(v):
    """A field validator: None or a finite number (NaN and ±inf are refused with a message)."""
    if v is not None and not math.isfinite(v):
        raise ValueError("must be a finite number")
    return v
