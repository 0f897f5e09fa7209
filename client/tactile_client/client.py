"""HTTP clients: ``TactileClient`` (sync, httpx.Client) and ``AsyncTactileClient`` (httpx.AsyncClient)."""

from __future__ import annotations

import asyncio
import base64
import time
from pathlib import Path

import httpx

from tactile_client.calibration import (
    CalibrationResult,
    check_timeout,
    finished,
    read_bristol_dir,
    reporter,
    upload_parts,
)
from tactile_client.errors import TactileError, from_response
from tactile_client.frames import many, to_bytes
from tactile_client.results import Health, PredictResult

DEFAULT_TIMEOUT = 30.0
UPLOAD_TIMEOUT = 120.0  # a calibration upload: up to a few hundred frames in one request
PAGE = 1000  # GET /v1/sensors: the service's largest page


def _headers(api_key: str | None) -> dict[str, str]:
    return {"Authorization": f"Bearer {api_key}"} if api_key else {}


def _ws_url(base_url: str) -> str:
    if base_url.startswith("https://"):
        return "wss://" + base_url[len("https://") :]
    if base_url.startswith("http://"):
        return "ws://" + base_url[len("http://") :]
    return base_url


def _check(response: httpx.Response) -> httpx.Response:
    if response.status_code >= 400:
        raise from_response(response)
    return response


def _predict_request(frames, sensor: str, encoding: str) -> dict:
    """httpx keyword arguments of ``POST /v1/predict``: multipart (raw frame bytes, any size) or JSON (base64)."""
    if encoding == "multipart":
        files = [("frames", (f"frame{i}.png", d, "application/octet-stream")) for i, d in enumerate(many(frames))]
        return {"data": {"sensor": sensor}, "files": files}
    if encoding == "json":
        return {"json": {"sensor": sensor, "frames": [base64.b64encode(f).decode("ascii") for f in many(frames)]}}
    raise ValueError(f"encoding is 'multipart' or 'json', not {encoding!r}")


def _sensor_body(id, model, preprocess_overrides, notes, reference_frame, sample_frames, replace) -> dict:
    body: dict = {"id": id, "model": model, "replace": bool(replace)}
    if preprocess_overrides is not None:
        body["preprocess_overrides"] = dict(preprocess_overrides)
    if notes:
        body["notes"] = notes
    if reference_frame is not None:
        body["reference_frame"] = base64.b64encode(to_bytes(reference_frame)).decode("ascii")
    if sample_frames is not None:
        body["sample_frames"] = [base64.b64encode(f).decode("ascii") for f in many(sample_frames)]
    return body


def _publish_parts(folder, aliases) -> tuple[dict, list]:
    folder = Path(folder)
    weights, manifest = folder / "model.safetensors", folder / "manifest.json"
    for p in (weights, manifest):
        if not p.is_file():
            raise FileNotFoundError(f"{p} is missing: a checkpoint folder holds model.safetensors and manifest.json")
    if isinstance(aliases, str):
        aliases = (aliases,)
    files = [
        ("file", ("model.safetensors", weights.read_bytes(), "application/octet-stream")),
        ("manifest", ("manifest.json", manifest.read_bytes(), "application/json")),
    ]
    return {"aliases": ",".join(aliases)}, files


class TactileClient:
    """A tactile-serve service over HTTP (and WebSocket for ``stream``/``hand``)."""

    def __init__(self, base_url: str, api_key: str | None = None, timeout: float = DEFAULT_TIMEOUT, **httpx_kwargs):
        self.base_url = base_url.rstrip("/")
        self.api_key = api_key
        self.timeout = timeout
        self._httpx_kwargs = httpx_kwargs
        self._client: httpx.Client | None = None

    @property
    def _http(self) -> httpx.Client:
        # Made on first use: an httpx client costs tens of ms of CPU (its TLS context), which a client that only
        # streams never needs.
        if self._client is None:
            self._client = httpx.Client(
                base_url=self.base_url, headers=_headers(self.api_key), timeout=self.timeout, **self._httpx_kwargs
            )
        return self._client

    def close(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None

    def __enter__(self) -> TactileClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def health(self) -> Health:
        r = self._http.get("/v2/health/ready")
        if r.status_code not in (200, 503):
            raise from_response(r)
        return Health.from_json(r.json(), r.status_code)

    def models(self) -> list[dict]:
        return _check(self._http.get("/v1/models")).json()

    def model(self, name: str, version: str | None = None) -> dict:
        params = {"version": version} if version else None
        return _check(self._http.get(f"/v1/models/{name}", params=params)).json()

    def sensors(self) -> list[dict]:
        out: list[dict] = []
        offset = 0
        while True:
            r = _check(self._http.get("/v1/sensors", params={"limit": PAGE, "offset": offset}))
            out.extend(r.json())
            nxt = r.headers.get("x-next-offset")
            if nxt is None:
                return out
            offset = int(nxt)

    def sensor(self, sensor_id: str) -> dict:
        return _check(self._http.get(f"/v1/sensors/{sensor_id}")).json()

    def predict(self, frames, sensor: str, encoding: str = "multipart") -> PredictResult:
        """Predictions for ``frames`` (bytes, paths or uint8 arrays; one or many) in input order. ``encoding``
        "multipart" sends the frames' bytes as they are; "json" sends them base64 in a JSON body."""
        r = self._http.post("/v1/predict", **_predict_request(frames, sensor, encoding))
        return PredictResult.from_json(_check(r).json())

    def register_sensor(
        self,
        id: str,
        model: str,
        preprocess_overrides: dict | None = None,
        notes: str = "",
        reference_frame=None,
        sample_frames=None,
        replace: bool = False,
    ) -> dict:
        body = _sensor_body(id, model, preprocess_overrides, notes, reference_frame, sample_frames, replace)
        return _check(self._http.post("/v1/sensors", json=body)).json()

    def delete_sensor(self, sensor_id: str) -> None:
        _check(self._http.delete(f"/v1/sensors/{sensor_id}"))

    def publish(self, name: str, folder, aliases=("staging",)) -> dict:
        data, files = _publish_parts(folder, aliases)
        return _check(self._http.post(f"/v1/models/{name}/versions", data=data, files=files)).json()

    def calibrate(
        self,
        sensor: str,
        data_dir,
        frames: int | None = 100,
        wait: bool = True,
        seed: int | None = None,
        progress=True,
        poll_s: float = 1.0,
        timeout: float | None = None,
    ) -> CalibrationResult:
        """Calibrate ``sensor`` from a Bristol-layout folder (``targets_images.csv`` + ``processed_images/``):
        upload ``frames`` rows (the first N; a seeded random N with ``seed``; None: all), then with ``wait`` follow
        the job (a stderr progress bar unless ``progress`` is False, or a callable per poll) until it ends. Returns
        the job's record; CalibrationFailed when it failed or was cancelled (Ctrl-C while waiting cancels it)."""
        csv_bytes, files = read_bristol_dir(data_dir, frames, seed)
        data, parts = upload_parts(csv_bytes, files, seed)
        r = self._http.post(
            f"/v1/sensors/{sensor}/calibrations", data=data, files=parts, timeout=max(self.timeout, UPLOAD_TIMEOUT)
        )
        job = CalibrationResult.from_json(_check(r).json())
        if not wait:
            return job
        return self.wait_calibration(job.id, progress=progress, poll_s=poll_s, timeout=timeout)

    def calibration(self, job_id: str) -> CalibrationResult:
        return CalibrationResult.from_json(_check(self._http.get(f"/v1/calibrations/{job_id}")).json())

    def calibrations(self, sensor: str) -> list[CalibrationResult]:
        r = _check(self._http.get(f"/v1/sensors/{sensor}/calibrations"))
        return [CalibrationResult.from_json(j) for j in r.json()]

    def cancel_calibration(self, job_id: str) -> CalibrationResult:
        return CalibrationResult.from_json(_check(self._http.delete(f"/v1/calibrations/{job_id}")).json())

    def wait_calibration(
        self, job_id: str, progress=True, poll_s: float = 1.0, timeout: float | None = None
    ) -> CalibrationResult:
        """Poll the job until it ends; its record, or CalibrationFailed. TimeoutError after ``timeout`` s."""
        show, t0 = reporter(progress), time.monotonic()
        job = self.calibration(job_id)
        show(job)
        try:
            while not job.ended:
                check_timeout(t0, timeout, job)
                time.sleep(poll_s)
                job = self.calibration(job_id)
                show(job)
        except KeyboardInterrupt:
            try:
                self.cancel_calibration(job_id)
            except TactileError:
                pass
            raise
        return finished(job)

    def stream(self, sensor: str, **kwargs):
        """A context manager over ``WS /v1/stream?sensor=ID``: ``send(frame)``, iterate answers in order."""
        from tactile_client.stream import Stream

        return Stream(_ws_url(self.base_url), [sensor], single=True, api_key=self.api_key, **kwargs)

    def hand(self, sensors, **kwargs):
        """A context manager over one ``WS /v1/stream`` for several sensors: ``send(sensor, frame)``."""
        from tactile_client.stream import Stream

        return Stream(_ws_url(self.base_url), list(sensors), single=False, api_key=self.api_key, **kwargs)


class AsyncTactileClient:
    """The async twin of TactileClient (httpx.AsyncClient, websockets' asyncio client)."""

    def __init__(self, base_url: str, api_key: str | None = None, timeout: float = DEFAULT_TIMEOUT, **httpx_kwargs):
        self.base_url = base_url.rstrip("/")
        self.api_key = api_key
        self.timeout = timeout
        self._httpx_kwargs = httpx_kwargs
        self._client: httpx.AsyncClient | None = None

    @property
    def _http(self) -> httpx.AsyncClient:
        if self._client is None:  # made on first use, as in TactileClient
            self._client = httpx.AsyncClient(
                base_url=self.base_url, headers=_headers(self.api_key), timeout=self.timeout, **self._httpx_kwargs
            )
        return self._client

    async def aclose(self) -> None:
        if self._client is not None:
            await self._client.aclose()
            self._client = None

    async def __aenter__(self) -> AsyncTactileClient:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.aclose()

    async def health(self) -> Health:
        r = await self._http.get("/v2/health/ready")
        if r.status_code not in (200, 503):
            raise from_response(r)
        return Health.from_json(r.json(), r.status_code)

    async def models(self) -> list[dict]:
        return _check(await self._http.get("/v1/models")).json()

    async def model(self, name: str, version: str | None = None) -> dict:
        params = {"version": version} if version else None
        return _check(await self._http.get(f"/v1/models/{name}", params=params)).json()

    async def sensors(self) -> list[dict]:
        out: list[dict] = []
        offset = 0
        while True:
            r = _check(await self._http.get("/v1/sensors", params={"limit": PAGE, "offset": offset}))
            out.extend(r.json())
            nxt = r.headers.get("x-next-offset")
            if nxt is None:
                return out
            offset = int(nxt)

    async def sensor(self, sensor_id: str) -> dict:
        return _check(await self._http.get(f"/v1/sensors/{sensor_id}")).json()

    async def predict(self, frames, sensor: str, encoding: str = "multipart") -> PredictResult:
        r = await self._http.post("/v1/predict", **_predict_request(frames, sensor, encoding))
        return PredictResult.from_json(_check(r).json())

    async def register_sensor(
        self,
        id: str,
        model: str,
        preprocess_overrides: dict | None = None,
        notes: str = "",
        reference_frame=None,
        sample_frames=None,
        replace: bool = False,
    ) -> dict:
        body = _sensor_body(id, model, preprocess_overrides, notes, reference_frame, sample_frames, replace)
        return _check(await self._http.post("/v1/sensors", json=body)).json()

    async def delete_sensor(self, sensor_id: str) -> None:
        _check(await self._http.delete(f"/v1/sensors/{sensor_id}"))

    async def publish(self, name: str, folder, aliases=("staging",)) -> dict:
        data, files = _publish_parts(folder, aliases)
        return _check(await self._http.post(f"/v1/models/{name}/versions", data=data, files=files)).json()

    async def calibrate(
        self,
        sensor: str,
        data_dir,
        frames: int | None = 100,
        wait: bool = True,
        seed: int | None = None,
        progress=True,
        poll_s: float = 1.0,
        timeout: float | None = None,
    ) -> CalibrationResult:
        """As TactileClient.calibrate."""
        csv_bytes, files = await asyncio.to_thread(read_bristol_dir, data_dir, frames, seed)
        data, parts = upload_parts(csv_bytes, files, seed)
        r = await self._http.post(
            f"/v1/sensors/{sensor}/calibrations", data=data, files=parts, timeout=max(self.timeout, UPLOAD_TIMEOUT)
        )
        job = CalibrationResult.from_json(_check(r).json())
        if not wait:
            return job
        return await self.wait_calibration(job.id, progress=progress, poll_s=poll_s, timeout=timeout)

    async def calibration(self, job_id: str) -> CalibrationResult:
        return CalibrationResult.from_json(_check(await self._http.get(f"/v1/calibrations/{job_id}")).json())

    async def calibrations(self, sensor: str) -> list[CalibrationResult]:
        r = _check(await self._http.get(f"/v1/sensors/{sensor}/calibrations"))
        return [CalibrationResult.from_json(j) for j in r.json()]

    async def cancel_calibration(self, job_id: str) -> CalibrationResult:
        return CalibrationResult.from_json(_check(await self._http.delete(f"/v1/calibrations/{job_id}")).json())

    async def wait_calibration(
        self, job_id: str, progress=True, poll_s: float = 1.0, timeout: float | None = None
    ) -> CalibrationResult:
        show, t0 = reporter(progress), time.monotonic()
        job = await self.calibration(job_id)
        show(job)
        while not job.ended:
            check_timeout(t0, timeout, job)
            await asyncio.sleep(poll_s)
            job = await self.calibration(job_id)
            show(job)
        return finished(job)

    def stream(self, sensor: str, **kwargs):
        from tactile_client.stream import AsyncStream

        return AsyncStream(_ws_url(self.base_url), [sensor], single=True, api_key=self.api_key, **kwargs)

    def hand(self, sensors, **kwargs):
        from tactile_client.stream import AsyncStream

        return AsyncStream(_ws_url(self.base_url), list(sensors), single=False, api_key=self.api_key, **kwargs)
