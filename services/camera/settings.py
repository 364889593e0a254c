"""Settings of the camera node: its driver and the preview it encodes for the UI.

Environment examples: ``EYESURG_DEVICE__TYPE=mylab_camera``, ``EYESURG_PREVIEW_HZ=10``.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

from shared.settings import STRICT, DeviceSettings, ServiceSettings


class CameraSettings(BaseModel):
    model_config = STRICT
    device: DeviceSettings = Field(default_factory=DeviceSettings)
    preview_hz: float = Field(12.0, gt=0, le=60)
    jpeg_quality: int = Field(80, ge=10, le=100)
    preview_max_width: int = Field(640, ge=64)
    # "auto": when the driver does not report the zoom, estimate it from the images (zoom_estimate.py)
    zoom_estimate: Literal["auto", "off"] = "auto"


# pydantic merges the bases' model_config; mypy sees a SettingsConfigDict against a ConfigDict
class CameraServiceSettings(ServiceSettings, CameraSettings):  # type: ignore[misc]
    """The camera service: the camera node's settings plus what every service has."""
