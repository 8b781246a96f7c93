"""Protobuf / gRPC modules generated from ``protos/`` by :mod:`mp_rbfn.service.grpc_gen.codegen`.

This file is the only one here that is hand-written and tracked; the rest is build output (see
.gitignore). Modules: ``mp_rbfn.service.grpc_gen.inference.grpc_service_pb2`` / ``grpc_service_pb2_grpc``
(KServe v2 / Triton protocol), ``mp_rbfn.service.grpc_gen.inference.model_config_pb2``, and
``mp_rbfn.service.grpc_gen.mprbfn.v1.motion_primitives_pb2`` / ``motion_primitives_pb2_grpc`` (domain API).

On import, a checkout that skipped installation generates them; in a checkout whose protos or
grpcio-tools changed since, they are regenerated (if that fails, the existing ones are kept, with a warning).
"""

import warnings as _warnings

from mp_rbfn.service.grpc_gen import codegen as _codegen

if not _codegen.is_generated():
    _codegen.generate()
elif _codegen.sources_available() and not _codegen.is_up_to_date():
    try:
        _codegen.generate()
    except (OSError, _codegen.CodegenError) as _exc:
        _warnings.warn(f"mp_rbfn.service.grpc_gen is stale and could not be regenerated: {_exc}", stacklevel=2)
