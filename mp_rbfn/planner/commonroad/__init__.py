"""CommonRoad scenarios through the service: ``mp-rbfn drive SCENARIO.xml``.

The project's side (``drive``, ``problem``, ``vehicle``, ``plots``, ``cli``) needs only numpy and the service's
clients; the CommonRoad side (``worker.py``: commonroad-io, commonroad-drivability-checker) runs as a separate
process in its own environment (``scripts/setup-commonroad.sh``), because commonroad-io pins protobuf 3.20.2
and the project's gRPC stack needs protobuf 6 (docs/commonroad.md).
"""
