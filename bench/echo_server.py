"""A WebSocket server that does no work: it answers every hand message at once with a JSON answer shaped like
``tactile-serve``'s. Driven by the same rig client, its latency is the floor that the machine, the transport and
the client set before any model runs (see ``bench/jitter.py``).

    python bench/echo_server.py --port 8765
"""

from __future__ import annotations

import argparse
import asyncio
import json

from websockets.asyncio.server import serve


async def answer_frames(ws) -> None:
    seq: dict[str, int] = {}
    async for message in ws:
        if isinstance(message, str) or len(message) < 2:
            continue
        n = message[0]
        sensor = bytes(message[1 : 1 + n]).decode("utf-8", "replace")
        k = seq.get(sensor, 0)
        seq[sensor] = k + 1
        await ws.send(json.dumps({"seq": k, "sensor": sensor, "z": 0.0, "latency_ms": 0.0, "dropped": 0}))


async def main(port: int) -> None:
    async with serve(answer_frames, "127.0.0.1", port, max_size=None, compression=None):
        print(f"echo server on ws://127.0.0.1:{port}", flush=True)
        await asyncio.Future()


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--port", type=int, required=True)
    asyncio.run(main(ap.parse_args().port))
