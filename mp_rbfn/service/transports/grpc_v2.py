"""gRPC transport of the Open Inference Protocol v2 (``inference.GRPCInferenceService``, KServe v2 / Triton): the
servicer converts protobuf messages to ``InferenceCore`` calls and back (``core/v2.py`` is the shared codec)."""

from __future__ import annotations

from typing import Any

import grpc
import numpy as np

from mp_rbfn.kernel.contract import ACCELERATIONS_NAME, INPUT_NAME
from mp_rbfn.kernel.errors import (
    MalformedRequestError,
    ModelNotFoundError,
    ModelNotReadyError,
)
from mp_rbfn.service.core.dataplane import InferenceCore
from mp_rbfn.service.core.v2 import (
    check_output_name,
    datatype_of,
    decode_input,
    model_interface,
    model_metadata,
    output_tensors,
    parse_version,
    server_metadata,
    tensor_bytes,
)
from mp_rbfn.service.grpc_gen.inference import grpc_service_pb2 as v2pb
from mp_rbfn.service.grpc_gen.inference import model_config_pb2 as configpb
from mp_rbfn.service.transports.grpc_common import (
    AnswerLimit,
    parse,
    status_of,
    stream_handler,
    unary_handler,
)

_CONFIG_TYPES = {"FP32": configpb.TYPE_FP32, "BOOL": configpb.TYPE_BOOL}


# ----------------------------------------------------------------------------------------------
# inference.GRPCInferenceService (KServe v2 / Triton)
# ----------------------------------------------------------------------------------------------
class InferenceServicer:
    def __init__(self, core: InferenceCore, limit: AnswerLimit) -> None:
        self.core = core
        self.limit = limit

    def handlers(self) -> dict[str, grpc.RpcMethodHandler]:
        return {
            "ServerLive": unary_handler(v2pb.ServerLiveRequest, self.server_live),
            "ServerReady": unary_handler(v2pb.ServerReadyRequest, self.server_ready),
            "ModelReady": unary_handler(v2pb.ModelReadyRequest, self.model_ready),
            "ServerMetadata": unary_handler(v2pb.ServerMetadataRequest, self.server_metadata),
            "ModelMetadata": unary_handler(v2pb.ModelMetadataRequest, self.model_metadata),
            "ModelConfig": unary_handler(v2pb.ModelConfigRequest, self.model_config),
            "ModelInfer": unary_handler(v2pb.ModelInferRequest, self.model_infer),
            "ModelStreamInfer": stream_handler(self.stream_answer, self.core.closing),
        }

    async def server_live(self, request: v2pb.ServerLiveRequest) -> v2pb.ServerLiveResponse:
        return v2pb.ServerLiveResponse(live=True)

    async def server_ready(self, request: v2pb.ServerReadyRequest) -> v2pb.ServerReadyResponse:
        return v2pb.ServerReadyResponse(ready=self.core.ready)

    async def model_ready(self, request: v2pb.ModelReadyRequest) -> v2pb.ModelReadyResponse:
        # Triton answers an unknown model with ready = false, not an error (tritonclient relies on it).
        try:
            self.core.resolve(request.name, parse_version(request.version))
        except (ModelNotFoundError, ModelNotReadyError):
            return v2pb.ModelReadyResponse(ready=False)
        return v2pb.ModelReadyResponse(ready=True)

    async def server_metadata(self, request: v2pb.ServerMetadataRequest) -> v2pb.ServerMetadataResponse:
        return v2pb.ServerMetadataResponse(**server_metadata())

    async def model_metadata(self, request: v2pb.ModelMetadataRequest) -> v2pb.ModelMetadataResponse:
        meta = model_metadata(self.core, request.name, parse_version(request.version))
        tensor = v2pb.ModelMetadataResponse.TensorMetadata
        return v2pb.ModelMetadataResponse(
            name=meta["name"], versions=meta["versions"], platform=meta["platform"],
            inputs=[tensor(**t) for t in meta["inputs"]], outputs=[tensor(**t) for t in meta["outputs"]],
        )  # fmt: skip

    async def model_config(self, request: v2pb.ModelConfigRequest) -> v2pb.ModelConfigResponse:
        """A minimal configuration: enough for clients that read the tensor names, types and dims."""
        meta = model_metadata(self.core, request.name, parse_version(request.version))
        (inp,), outs = meta["inputs"], meta["outputs"]
        config = configpb.ModelConfig(
            name=meta["name"], platform=meta["platform"], backend="onnxruntime", max_batch_size=0,
            input=[configpb.ModelInput(name=inp["name"], data_type=configpb.TYPE_FP32, dims=inp["shape"])],
            output=[configpb.ModelOutput(name=o["name"], data_type=_CONFIG_TYPES[o["datatype"]], dims=o["shape"])
                    for o in outs],
            # the vehicle profile (the REST metadata's "parameters"): Triton's config parameters are strings
            parameters={k: configpb.ModelParameter(string_value=str(v)) for k, v in meta["parameters"].items()},
        )  # fmt: skip
        return v2pb.ModelConfigResponse(config=config)

    async def model_infer(self, request: v2pb.ModelInferRequest) -> v2pb.ModelInferResponse:
        version = parse_version(request.model_version)
        self.core.resolve(request.model_name, version)  # an unknown model is NOT_FOUND whatever the body
        fields, model, outputs = model_interface(self.core, request.model_name, version)
        queries = _infer_queries(request, fields, model)
        self.limit.check(len(queries))
        names = [check_output_name(output.name, outputs, model) for output in request.outputs]
        result = await self.core.predict(
            queries, model=request.model_name, version=version, strict=_strict(request),
            accelerations=ACCELERATIONS_NAME in names, transport="grpc-v2",
        )  # fmt: skip
        tensors = output_tensors(names, result)
        meta = v2pb.ModelInferResponse.InferOutputTensor
        return v2pb.ModelInferResponse(
            model_name=result.model, model_version=str(result.version), id=request.id,
            outputs=[meta(name=name, datatype=datatype_of(array), shape=array.shape) for name, array in tensors],
            raw_output_contents=[tensor_bytes(array) for _, array in tensors],
        )  # fmt: skip

    async def stream_answer(self, data: bytes) -> v2pb.ModelStreamInferResponse:
        """As Triton does: a failed request is a response with ``error_message``; the stream stays open."""
        request_id = ""
        try:
            request = parse(v2pb.ModelInferRequest, data)
            request_id = request.id
            return v2pb.ModelStreamInferResponse(infer_response=await self.model_infer(request))
        except Exception as exc:
            _, message = status_of(exc)
        # The id is not read by tritonclient on errors, but lets other clients match the error to its request.
        return v2pb.ModelStreamInferResponse(
            error_message=message, infer_response=v2pb.ModelInferResponse(id=request_id)
        )


def _infer_queries(request: v2pb.ModelInferRequest, fields: tuple[str, ...], model: str) -> np.ndarray:
    """The one input tensor, from ``raw_input_contents`` or the typed ``contents``, as float32 [N, F] (F: the
    ``model``'s ``fields``)."""
    if len(request.inputs) != 1:
        raise MalformedRequestError(f"the model takes exactly one input ({INPUT_NAME!r}), got {len(request.inputs)}")
    tensor = request.inputs[0]
    raw: bytes | None = None
    data: Any = None
    if request.raw_input_contents:
        if len(request.raw_input_contents) != 1:
            raise MalformedRequestError(
                f"raw_input_contents holds {len(request.raw_input_contents)} buffers for 1 input"
            )
        raw = request.raw_input_contents[0]
    else:
        contents = tensor.contents.fp64_contents if tensor.datatype == "FP64" else tensor.contents.fp32_contents
        data = np.asarray(contents, dtype=np.float64)
    return decode_input(tensor.name, tensor.datatype, list(tensor.shape), raw, data, fields, model)


def _strict(request: v2pb.ModelInferRequest) -> bool | None:
    """The optional ``strict`` request parameter (bool): reject queries outside the training domain."""
    if "strict" not in request.parameters:
        return None
    param = request.parameters["strict"]
    if param.WhichOneof("parameter_choice") != "bool_param":
        raise MalformedRequestError("parameter 'strict' must be a bool")
    return bool(param.bool_param)


def _parameter(value: str | float) -> v2pb.InferParameter:
    """A metadata parameter as the OIP's typed value: strings as string_param, numbers as double_param."""
    return (
        v2pb.InferParameter(string_param=value) if isinstance(value, str) else v2pb.InferParameter(double_param=value)
    )
