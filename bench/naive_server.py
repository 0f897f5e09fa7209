"""Peer (a): the naive server. FastAPI, one eager fp32 model call per request, no batching across requests.

``python bench/naive_server.py --checkpoint DIR --port P``. ``POST /predict`` with ``{"frames": [base64 PNG, ...]}``
answers ``{"predictions": [{target: value}, ...]}``; ``GET /health`` is 200 once the model is loaded. It uses the
project's own decoding, preprocessing and model code (so only the serving strategy differs): every request decodes
its frames and calls the fp32 model on them in FastAPI's thread pool, the way a first FastAPI wrapper would.
"""

from __future__ import annotations

import argparse
import base64

import uvicorn
from fastapi import FastAPI, HTTPException
from pydantic import BaseModel

from tactile.frames import FrameError, decode_frame
from tactile.predictor import Predictor


class Body(BaseModel):
    frames: list[str]


def create_app(checkpoint: str) -> FastAPI:
    predictor = Predictor.from_files(f"{checkpoint}/model.safetensors", f"{checkpoint}/manifest.json", precision="fp32")
    app = FastAPI()

    @app.get("/health")
    def health():
        return {"ok": True}

    @app.post("/predict")
    def predict(body: Body):  # a plain def: FastAPI runs it in its thread pool, one model call per request
        try:
            images = [decode_frame(base64.b64decode(f)) for f in body.frames]
        except (FrameError, ValueError) as e:
            raise HTTPException(422, str(e)) from None
        return {"predictions": predictor.to_dicts(predictor.predict(images))}

    return app


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--port", type=int, required=True)
    args = ap.parse_args()
    uvicorn.run(create_app(args.checkpoint), host="127.0.0.1", port=args.port, log_level="warning")


if __name__ == "__main__":
    main()
