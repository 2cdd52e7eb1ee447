"""Value types every layer shares: the strict request base, finite floats, the device names.

Kept apart from the domain modules so that a scene, a training request, a manifest and an HTTP
schema all mean the same thing by "a finite number" or "a device", without importing each other.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Annotated, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, Strict

__all__ = ["Closing", "Device", "FiniteFloat", "StrictModel"]

FiniteFloat = Annotated[float, Strict(), Field(allow_inf_nan=False)]
"""A JSON number that is finite: no NaN, no infinity, no numeric strings, no booleans."""

Device = Literal["cpu", "cuda", "auto"]
"""Where a model runs; `auto` picks the GPU when one is present."""


class StrictModel(BaseModel):
    """Base for every request-facing model: unknown fields are an error, not ignored."""

    model_config = ConfigDict(extra="forbid", frozen=True)


_Resource = TypeVar("_Resource", bound="Closing")


class Closing(ABC):
    """A resource that holds a process, a connection or a simulator: `with` closes it on the
    way out, whatever ends the block."""

    @abstractmethod
    def close(self) -> None:
        """Release what the resource holds; safe to call twice."""

    def __enter__(self: _Resource) -> _Resource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
