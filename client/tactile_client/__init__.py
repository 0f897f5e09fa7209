"""Python client of the tactile-serve TacTip service (httpx + websockets; no torch, no OpenCV).

from tactile_client import TactileClient

tc = TactileClient("http://127.0.0.1:8000")
result = tc.predict(["frame0.png", "frame1.png"], sensor="sim_tip_0")
print(result[0].targets, result.units, result[0].trust.ood_level)
"""

from tactile_client.calibration import CalibrationFailed, CalibrationResult, read_bristol_dir
from tactile_client.client import AsyncTactileClient, TactileClient
from tactile_client.errors import (
    Conflict,
    Forbidden,
    Invalid,
    NotFound,
    Overloaded,
    StoreFull,
    StreamClosed,
    TactileError,
    Unauthorized,
    Unresolvable,
)
from tactile_client.frames import encode_png
from tactile_client.framing import pack, unpack
from tactile_client.results import FramePrediction, Health, PredictResult, StreamAnswer, Trust
from tactile_client.stream import AsyncStream, Counts, Disconnect, Stream

__all__ = [
    "AsyncStream",
    "AsyncTactileClient",
    "CalibrationFailed",
    "CalibrationResult",
    "Conflict",
    "Counts",
    "Disconnect",
    "Forbidden",
    "FramePrediction",
    "Health",
    "Invalid",
    "NotFound",
    "Overloaded",
    "PredictResult",
    "StoreFull",
    "Stream",
    "StreamAnswer",
    "StreamClosed",
    "TactileClient",
    "TactileError",
    "Trust",
    "Unauthorized",
    "Unresolvable",
    "encode_png",
    "pack",
    "read_bristol_dir",
    "unpack",
]
