"""Peer (b): LitServe with its dynamic batching, on the same eager fp32 model.

``python bench/litserve_server.py --checkpoint DIR --port P [--max-batch-size 16] [--batch-timeout 0.01]``.
``POST /predict`` with ``{"frames": [base64 PNG, ...]}`` answers ``{"predictions": [...]}``; ``GET /health``.
LitServe gathers up to ``max_batch_size`` requests (waiting at most ``batch_timeout`` s) and the API below
concatenates their frames into one model call, so a request of 16 frames and 16 requests of one frame both batch.
Decoding and preprocessing run in ``decode_request`` (LitServe's place for it), with the project's own code.
"""

from __future__ import annotations

import argparse
import base64

import litserve as ls
import numpy as np


class TactileAPI(ls.LitAPI):
    def __init__(self, checkpoint: str, **kw):
        super().__init__(**kw)
        self.checkpoint = checkpoint

    def setup(self, device):
        from tactile.predictor import Predictor

        self.predictor = Predictor.from_files(
            f"{self.checkpoint}/model.safetensors", f"{self.checkpoint}/manifest.json", precision="fp32"
        )

    def decode_request(self, request):
        from tactile.frames import decode_frame

        return np.stack([self.predictor.preprocess(decode_frame(base64.b64decode(f))) for f in request["frames"]])

    def batch(self, inputs):
        # Each request brings its own number of frames: one model call on all of them, split again in unbatch.
        self._sizes = [len(x) for x in inputs]
        return np.concatenate(inputs)

    def unbatch(self, output):
        return np.split(output, np.cumsum(self._sizes)[:-1])

    def predict(self, x):
        return self.predictor.predict_processed(x)

    def encode_response(self, output):
        return {"predictions": self.predictor.to_dicts(output)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--max-batch-size", type=int, default=16)
    ap.add_argument("--batch-timeout", type=float, default=0.01)
    args = ap.parse_args()
    api = TactileAPI(args.checkpoint, max_batch_size=args.max_batch_size, batch_timeout=args.batch_timeout)
    server = ls.LitServer(api, accelerator="cpu", workers_per_device=1, timeout=300)
    server.run(host="127.0.0.1", port=args.port, generate_client_file=False)


if __name__ == "__main__":
    main()
