"""The app's frame decoder (kept under its former name until the app wires :class:`service.served.FrameDecoder`)."""

from __future__ import annotations

from service.domain import BadFrame, Priority
from service.served import FrameDecoder


class Inference(FrameDecoder):
    def __init__(self, settings, metrics=None):
        super().__init__(settings.preprocess_threads, max_side=settings.max_frame_side, max_bytes=settings.max_frame_bytes)

    async def prepare_frames(self, predictor, overrides, frames, *, priority: Priority = Priority.BATCH):
        from service.errors import serving_error

        try:
            return await self.prepare(predictor, overrides, frames, priority)
        except BadFrame as e:
            raise serving_error(e) from None
