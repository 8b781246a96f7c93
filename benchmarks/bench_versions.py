"""Inference latency of published model versions side by side: does a bigger model earn its cost?

Every version runs in this process as the server runs it (``LoadedModel.load(...).run``: its session options,
and large batches in cache-sized slices), on the same seeded queries, in interleaved blocks (v1, v2, v1, v2, ...),
at the paper's Table IV sizes 50 / 3 500 / 13 000 and on 1 and 2 intra-op threads. The ratio column is each
version's median over the first one's.

    .venv/bin/python benchmarks/bench_versions.py --versions 1 2 [--quick] [--write-docs]
"""

from __future__ import annotations

import functools
import sys

import common
import numpy as np

from mp_rbfn.service.core.sessions import LoadedModel
from mp_rbfn.service.registry import Registry

SIZES = (50, 3500, 13000)


def main(argv: list[str] | None = None) -> int:
    p = common.parser("bench_versions.py", __doc__.split("\n\n")[0] if __doc__ else "")
    p.add_argument("--versions", type=int, nargs="+", default=[1], help="versions of --name to compare")
    p.add_argument("--name", default=common.MODEL_NAME, help="model name")
    p.add_argument("--models-dir", default=str(common.MODELS_DIR), help="the registry")
    argv = list(sys.argv[1:] if argv is None else argv)
    args = p.parse_args(argv)
    sizes = (50, 500) if args.quick else SIZES
    budget = 0.3 if args.quick else 3.0
    registry = Registry(args.models_dir)
    lines = [*common.header(argv, args.quick, ["onnxruntime"])]
    rows = []
    versions = list(dict.fromkeys(args.versions))
    for threads in (1, 2):
        sessions = {v: LoadedModel.load(registry.load(args.name, v), threads) for v in versions}
        for n in sizes:
            q = common.queries(n, args.seed)
            medians: dict[int, list[float]] = {v: [] for v in args.versions}
            for _ in range(2):  # interleaved blocks: drift in machine load hits every version alike
                for v, session in sessions.items():
                    call = functools.partial(session.run, q)
                    medians[v].append(common.median_ms(common.repeat(call, budget, 5, 2000)))
            base = float(np.median(medians[versions[0]]))
            for v in versions:
                ms = float(np.median(medians[v]))
                rows.append([f"{args.name}/{v}", threads, n, common.fmt(ms, 3), f"{ms / base:.2f}x"])
    lines += common.table(["version", "threads", "queries", "median [ms]", "ratio to first"], rows)
    return common.finish(args, "bench_versions", lines)


if __name__ == "__main__":
    raise SystemExit(main())
