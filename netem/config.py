"""Network emulation configuration (placeholder; the netem helper owns this file)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class NetworkConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
