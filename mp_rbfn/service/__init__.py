"""mp-rbfn inference service: contracts, registry and transports (no torch, no casadi)."""
