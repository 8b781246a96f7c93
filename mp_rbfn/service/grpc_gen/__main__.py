"""``python -m mp_rbfn.service.grpc_gen [--force | --check]``: (re)generate the gRPC modules from protos/."""

from mp_rbfn.service.grpc_gen.codegen import main

raise SystemExit(main())
