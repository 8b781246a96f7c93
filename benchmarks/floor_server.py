"""The service's stack with nothing of the service in it: the floor that ``bench_floor.py`` measures the server against.

One process, as ``mp-rbfn serve`` runs: uvicorn with uvloop and httptools (TCP_NODELAY) and a grpc.aio server on the
same event loop. Its routes have the real server's paths and answer with the real server's own answer bytes, recorded
by ``bench_floor.py`` (DIR/answers.pkl: route -> query count -> (body, headers)), after doing the least a server must
do with the request: REST parses the JSON body (orjson) or views the raw one (numpy), gRPC parses the request message;
then the answer of that many queries goes back as it is (a stream answer gets the request's ids, as the real one).
No validation, no model, no middleware, no metrics.

    .venv/bin/python benchmarks/floor_server.py DIR  # prints "floor REST http://H:P gRPC H:P", serves till stdin ends
"""

from __future__ import annotations

import asyncio
import pickle
import socket
import struct
import sys
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import numpy as np
import orjson
from fastapi import FastAPI, Request, Response  # module level: FastAPI resolves the route's annotations here

Answers = dict[str, dict[int, tuple[bytes, dict[str, str]]]]


def rest_app(answers: Answers) -> FastAPI:
    """A FastAPI app with POST /v1/trajectories: JSON or raw float32 queries in, the recorded answer out."""
    app = FastAPI(docs_url=None, redoc_url=None, openapi_url=None)

    @app.post("/v1/trajectories")
    async def trajectories(request: Request) -> Response:
        body = await request.body()
        if request.headers.get("content-type", "").startswith("application/json"):
            n, route = len(orjson.loads(body)["queries"]), "rest-json"
        else:
            n, route = len(np.frombuffer(body, dtype="<f4").reshape(-1, 5)), "rest-binary"
        payload, headers = answers[route][n]
        return Response(payload, headers=headers)

    return app


def grpc_handlers(answers: Answers) -> Any:
    """mprbfn.v1.MotionPrimitives Predict and PredictStream: the request parsed, the recorded answer sent."""
    import grpc

    from mp_rbfn.service.grpc_gen.mprbfn.v1 import motion_primitives_pb2 as mppb
    from mp_rbfn.service.transports.grpc_domain import _key

    async def predict(data: bytes, context: Any) -> bytes:
        request = mppb.PredictRequest()
        request.ParseFromString(data)
        return answers["grpc-unary"][int(request.n)][0]

    async def stream(requests: AsyncIterator[bytes], context: Any) -> AsyncIterator[bytes]:
        async for data in requests:
            request = mppb.StreamRequest()
            request.ParseFromString(data)
            rid = request.predict.request_id.encode()
            inner = answers["grpc-unary"][int(request.predict.n)][0] + _key(6, len(rid)) + rid  # field 6: request_id
            # StreamResponse: result = 1, request_id = 3, server_time_s = 4 (a double: 9 bytes, as the real answer's)
            yield _key(1, len(inner)) + inner + _key(3, len(rid)) + rid + b"\x21" + struct.pack("<d", 1e-3)

    identity = None  # bytes in, bytes out: parsing is the handlers' own, as in the real servicer
    return grpc.method_handlers_generic_handler(
        "mprbfn.v1.MotionPrimitives",
        {
            "Predict": grpc.unary_unary_rpc_method_handler(predict, identity, identity),
            "PredictStream": grpc.stream_stream_rpc_method_handler(stream, identity, identity),
        },
    )


async def serve(directory: Path) -> None:
    import grpc
    import uvicorn

    answers: Answers = pickle.loads((directory / "answers.pkl").read_bytes())
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # as mp-rbfn serve's listening socket
    sock.bind(("127.0.0.1", 0))
    sock.listen(128)
    sock.setblocking(False)
    config = uvicorn.Config(rest_app(answers), lifespan="off", access_log=False, log_config=None, ws="none",
                            http="httptools")  # fmt: skip
    http = uvicorn.Server(config)
    server = grpc.aio.server(options=[("grpc.max_send_message_length", -1), ("grpc.max_receive_message_length", -1)])
    server.add_generic_rpc_handlers((grpc_handlers(answers),))
    port = server.add_insecure_port("127.0.0.1:0")
    await server.start()
    task = asyncio.create_task(http.serve(sockets=[sock]))
    while not http.started:
        await asyncio.sleep(0.01)
    print(f"floor REST http://127.0.0.1:{sock.getsockname()[1]} gRPC 127.0.0.1:{port}", flush=True)
    await asyncio.get_running_loop().run_in_executor(None, sys.stdin.read)  # until the benchmark closes stdin
    http.should_exit = True
    await task
    await server.stop(None)


def main() -> int:
    import uvloop

    uvloop.run(serve(Path(sys.argv[1])))
    return 0


if __name__ == "__main__":
    sys.exit(main())
