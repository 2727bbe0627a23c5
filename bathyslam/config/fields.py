"""What every config model shares: the strict base model (one-line errors come from its
refusals) and the field types of more than one section."""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, PlainValidator


def _ordered(value: tuple[float, float]) -> tuple[float, float]:
    if value[0] > value[1]:
        raise ValueError(f"range must be [low, high], got [{value[0]}, {value[1]}]")
    return value


Range = Annotated[tuple[float, float], AfterValidator(_ordered)]


def _cap(value: Any) -> int | str:
    """A per-keyframe cap: "auto" or a count (one message, not one per union branch)."""
    if value == "auto" or (type(value) is int and value >= 0):
        return value
    raise ValueError("expected auto or a whole number >= 0 (0: no cap)")


Cap = Annotated[int | Literal["auto"], PlainValidator(_cap)]  # a per-keyframe cap


def _length(value: Any) -> float | str:
    """A length the survey can set: "auto" or a finite number of metres > 0."""
    if value == "auto":
        return value
    if isinstance(value, (int, float)) and not isinstance(value, bool) \
            and math.isfinite(value) and value > 0:
        return float(value)
    raise ValueError("expected auto or a finite number of metres > 0")


Length = Annotated[float | Literal["auto"], PlainValidator(_length)]  # "auto": scales.py
MAX_WORKERS = 1024


class StrictModel(BaseModel):
    """Base model: unknown keys are errors, assignments are validated, NaN and infinities are
    refused (no setting here means anything with them)."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)
