"""What the gRPC servicers share: the one mapping of errors to gRPC status codes, request parsing from raw bytes,
the unary and bidirectional handler wrappers, and the per-answer query cap (``AnswerLimit``).

The handlers take the request as raw bytes and parse it themselves: grpc's own deserialization answers
a body that is not a valid message with UNKNOWN, and in a stream would end the stream. Parsed here, it is
INVALID_ARGUMENT naming the message type, and inside a stream one error response.

One answer message carries at most ``--grpc-max-answer-queries`` queries (``AnswerLimit``): grpcio copies each
answer whole into its C core on the event-loop thread, holding the GIL, and every other call (health included)
waits for that copy; a larger batch is refused RESOURCE_EXHAUSTED before inference, naming the limit and the ways
around it (several messages, REST).

Streams answer their requests one at a time, in order: a planner sends one request per replanning step
and waits for it, so nothing is gained by running them concurrently, and the order is the simplest
contract for the client.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any, TypeVar

import grpc
from google.protobuf.message import DecodeError, Message

from mp_rbfn.kernel.contract import N_NODES, QUERY_FIELDS_A0, STATE_ORDER
from mp_rbfn.kernel.errors import (
    BatchTooLargeError,
    MalformedRequestError,
    MpRbfnError,
)
from mp_rbfn.service.grpc_gen.inference import model_config_pb2 as configpb
from mp_rbfn.service.settings import ServeSettings

log = logging.getLogger(__name__)

_QUERY_BYTES = len(QUERY_FIELDS_A0) * 4  # the widest query: the a0 variant's

M = TypeVar("M", bound=Message)

# The largest answer per query [bytes], a grid's: trajectory float32 [31, 5], in_domain uint8, p_feasible and
# kinematic_violation float32, the query float32 [6] (a0 variant) and accelerations float32 [31] (777; without
# accelerations and with five fields 649, Predict 629).
ANSWER_BYTES_PER_QUERY = N_NODES * len(STATE_ORDER) * 4 + 1 + 4 + 4 + _QUERY_BYTES + N_NODES * 4
# Beyond the arrays: names, ids, field keys; a request_id is echoed, so a client's huge one is bounded by this.
_ANSWER_SLACK_BYTES = 1 << 20


def max_answer_bytes(settings: ServeSettings) -> int:
    """grpc's ``max_send_message_length``: the largest allowed answer and a little more, nothing larger is sent."""
    return settings.grpc_max_answer_queries * ANSWER_BYTES_PER_QUERY + _ANSWER_SLACK_BYTES


class AnswerLimit:
    """``--grpc-max-answer-queries``: the most queries one answer message carries, checked before inference."""

    def __init__(self, limit: int) -> None:
        self.limit = limit

    def _why(self) -> str:
        return (
            f"the limit is {self.limit} (--grpc-max-answer-queries, MPRBFN_GRPC_MAX_ANSWER_QUERIES: the server "
            "copies each answer whole on its event loop, and every other call waits meanwhile)"
        )

    def check(self, n: int) -> None:
        if n > self.limit:
            raise BatchTooLargeError(
                f"{n} queries in one gRPC answer; {self._why()}. Send at most {self.limit} queries a message "
                "(several Predict calls or PredictStream messages), or use REST (POST /v1/trajectories streams "
                "large answers)"
            )

    def check_grid(self, n: int) -> None:
        if n > self.limit:
            raise BatchTooLargeError(
                f"the grid has {n} points, more than one gRPC answer carries; {self._why()}. Narrow its ranges or "
                "split them over several PredictGrid calls or PredictStream messages, or use REST (POST "
                "/v1/trajectories/grid streams large answers)"
            )


# ----------------------------------------------------------------------------------------------
# Errors and parsing: the one mapping to gRPC status codes
# ----------------------------------------------------------------------------------------------
def status_of(exc: BaseException) -> tuple[grpc.StatusCode, str]:
    """The gRPC status and message for an exception raised while answering a request."""
    if isinstance(exc, MpRbfnError):
        return grpc.StatusCode[exc.grpc_code], str(exc)
    # Must never happen: every client mistake is a domain error. Log it for the bug report, keep serving.
    log.error("internal error answering a gRPC request", exc_info=exc)
    return grpc.StatusCode.INTERNAL, f"internal server error ({type(exc).__name__}); see the server log"


def parse(message_type: type[M], data: bytes) -> M:
    message = message_type()
    try:
        message.ParseFromString(data)
    except DecodeError:
        raise MalformedRequestError(
            f"the request ({len(data)} bytes) is not a valid {message_type.DESCRIPTOR.full_name} message"
        ) from None
    return message


def serialize(message: Message | bytes) -> bytes:
    return message if isinstance(message, bytes) else message.SerializeToString()


# Answers from this size on are serialized on a worker thread: a 100 000-query answer is 68 MB, and its copies
# (bytes fields, the serialized message) held the event loop ~100 ms while it served every other call.
_SERIALIZE_OFF_LOOP_BYTES = 1 << 20


async def serialized(message: Message | bytes) -> Message | bytes:
    if isinstance(message, bytes) or message.ByteSize() < _SERIALIZE_OFF_LOOP_BYTES:
        return message
    return await asyncio.to_thread(message.SerializeToString)


_CONFIG_TYPES = {"FP32": configpb.TYPE_FP32, "BOOL": configpb.TYPE_BOOL}


Unary = Callable[[Any], Awaitable[Message | bytes]]
Answer = Callable[[bytes], Awaitable[Message | bytes]]


def unary_handler(message_type: type[Message], behavior: Unary) -> grpc.RpcMethodHandler:
    """A unary handler: parse, delegate, and turn any exception into the call's status."""

    async def handle(data: bytes, context: grpc.aio.ServicerContext) -> Message | bytes:
        try:
            return await serialized(await behavior(parse(message_type, data)))
        except Exception as exc:
            code, message = status_of(exc)
        await context.abort(code, message)
        raise AssertionError("unreachable: abort raises")

    return grpc.unary_unary_rpc_method_handler(handle, response_serializer=serialize)


def stream_handler(answer: Answer, closing: asyncio.Event) -> grpc.RpcMethodHandler:
    """A bidirectional handler: one answer per request, in order. ``answer`` turns failures into an error
    message of its protocol, so a bad request never ends the stream. Once ``closing`` is set (the server
    stops) a stream waiting for its next request ends (status OK), so idle planners' streams do not hold the
    shutdown for its whole grace period; a request being answered is finished first."""

    async def handle(
        requests: AsyncIterator[bytes], context: grpc.aio.ServicerContext
    ) -> AsyncIterator[Message | bytes]:
        stop = asyncio.ensure_future(closing.wait())
        it = aiter(requests)
        try:
            while True:
                data = asyncio.ensure_future(anext(it))
                await asyncio.wait((data, stop), return_when=asyncio.FIRST_COMPLETED)
                if not data.done():  # closing while idle
                    data.cancel()
                    return
                try:
                    message = data.result()
                except StopAsyncIteration:
                    return
                yield await serialized(await answer(message))
        finally:
            stop.cancel()

    return grpc.stream_stream_rpc_method_handler(handle, response_serializer=serialize)
