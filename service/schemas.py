"""The REST API's request and response models (pydantic), and the error body shape."""
from __future__ import annotations

from typing import TYPE_CHECKING, Any, Literal

from pydantic import BaseModel, Field

from superfusion.runtime.types import LINE_CLASS_NAMES, LINE_CLASSES

if TYPE_CHECKING:
    ClassName = str
else:  # the map element classes of runtime.types' table, as the OpenAPI enum of ``ElementOut.type``
    ClassName = Literal[LINE_CLASS_NAMES]

EXAMPLE_CALIBRATION = {
    "intrinsics": [[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]],
    "cam_to_ego": {"rotation": [0.5, -0.5, 0.5, -0.5], "translation": [1.7, 0.0, 1.5]},
    "lidar_to_ego": {"rotation": [0.7071068, 0.0, 0.0, -0.7071068], "translation": [0.94, 0.0, 1.84]},
    "ego_pose": {"rotation": [1.0, 0.0, 0.0, 0.0], "translation": [600.0, 1600.0, 0.0]},
    "token": "my-frame-0001",
}


class ElementOut(BaseModel):
    type: ClassName
    cls: int = Field(description="class id: " + ", ".join(f"{c} {LINE_CLASS_NAMES[k]}" for k, c in enumerate(LINE_CLASSES)))
    pts: list[list[float]] = Field(description="polyline [[x, y], ...] in ego metres, ordered along the line")
    pts_global: list[list[float]] | None = Field(None, description="the polyline in global metres (when ego_pose is given)")
    confidence_level: float


class MapResponse(BaseModel):
    token: str
    model_sha256: str
    elements: list[ElementOut]
    timings_ms: dict[str, float]
    warnings: list[str] = Field(default_factory=list, description="what degraded this prediction, e.g. fewer "
                                                                   "LiDAR sweeps than the model was trained with")
    rendering_png_b64: str | None = None
    view: dict[str, Any] | None = Field(None, description="with ?view=true: what the map viewer draws (calibration "
                                                            "matrices, LiDAR points in ego metres, the grid)")


class ErrorBody(BaseModel):
    field: str
    expected: str
    message: str


class ErrorResponse(BaseModel):
    error: ErrorBody


class MapJSONRequest(BaseModel):
    image_b64: str = Field(description="JPEG or PNG bytes, base64")
    points_b64: str = Field(description="nuScenes .pcd.bin (float32 x5) or .npy bytes, base64")
    points_format: Literal["pcd.bin", "npy"] = "pcd.bin"
    calibration: dict[str, Any] = Field(examples=[EXAMPLE_CALIBRATION])
    sweeps_b64: list[str] = Field(default_factory=list, description="one buffer per calibration.sweeps entry")


#: the error responses every map route documents
ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorResponse} for code in (400, 401, 413, 422, 503)}


def error_body(field: str, expected: str, message: str) -> dict:
    """The JSON body of every 4xx / 5xx: {"error": {"field", "expected", "message"}}."""
    return {"error": {"field": field, "expected": expected, "message": message}}
