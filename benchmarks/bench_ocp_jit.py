"""The OCP with and without CasADi's JIT (``mp-rbfn solve --jit``): cold solves side by side, and the compile cost.

``JerkOptimalOcp("fatrop", max_iter=100)`` against the same OCP built with ``jit=True`` (its cost, constraints and
derivatives compiled by gcc -O2 instead of run by CasADi's virtual machine), on the first ``--n`` feasible queries of
the off-grid fixture (``tests/fixtures/offgrid.npz``), cold starts, the two interleaved query by query so that load
drift is shared. Prints the median and p90 solver time per feasible solve of each, their ratio, the queries each
found, the largest state difference between the two solutions and the build (compile) time.

Issue 15, item 4's target: the median per feasible solve <= 3 ms.

    .venv/bin/python benchmarks/bench_ocp_jit.py [--quick] [--n 300] [--write-docs]
"""

from __future__ import annotations

import shutil
import sys
import time
from collections.abc import Sequence

import common
import numpy as np

from mp_rbfn.training.ocp import JIT_COMPILER, JIT_FLAGS, JerkOptimalOcp, converged

FIXTURE = common.REPO / "tests" / "fixtures" / "offgrid.npz"
MAX_ITER = 100  # the solve command's default
TARGET_MEDIAN_MS = 3.0


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = common.parser("bench_ocp_jit.py", (__doc__ or "").split("\n")[0])
    p.add_argument("--n", type=int, default=300, help="feasible fixture queries to solve")
    args = p.parse_args(argv)
    if shutil.which(JIT_COMPILER) is None:
        common.log(f"no {JIT_COMPILER} on PATH: the JIT needs a C compiler")
        return 2
    n = 5 if args.quick else args.n
    with np.load(FIXTURE) as data:
        queries = np.asarray(data["queries"][:n], dtype=np.float64)
    t0 = time.perf_counter()
    plain = JerkOptimalOcp("fatrop", max_iter=MAX_ITER)
    plain_build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    compiled = JerkOptimalOcp("fatrop", max_iter=MAX_ITER, jit=True)
    jit_build_s = time.perf_counter() - t0
    common.log(f"built: plain {plain_build_s:.1f} s, jit {jit_build_s:.1f} s; solving {len(queries)} queries ...")
    times: dict[str, list[float]] = {"plain": [], "jit": []}
    found = {"plain": 0, "jit": 0}
    gap = 0.0
    for i, q in enumerate(queries):
        order = (("plain", plain), ("jit", compiled)) if i % 2 == 0 else (("jit", compiled), ("plain", plain))
        sols = {}
        for name, ocp in order:
            sol = ocp.solve(q)
            sols[name] = sol
            if converged(sol):
                found[name] += 1
                times[name].append(sol.solve_time_s)
        if converged(sols["plain"]) and converged(sols["jit"]):
            gap = max(gap, float(np.abs(sols["plain"].states - sols["jit"].states).max()))
    med = {k: common.median_ms(v) for k, v in times.items()}
    p90 = {k: common.pct(v, 90) for k, v in times.items()}
    lines = common.header(argv, args.quick, ["casadi"])
    lines += [
        f"fatrop, max_iter {MAX_ITER}, cold starts on the first {len(queries)} feasible off-grid fixture queries, the "
        f"two OCPs interleaved; solver time per feasible solve (ms); JIT: {JIT_COMPILER} {' '.join(JIT_FLAGS)}.",
        "",
    ]
    lines += common.table(
        ["OCP", "build [s]", "found", "median [ms]", "p90 [ms]", "median / plain"],
        [
            ["plain (CasADi's virtual machine)", f"{plain_build_s:.1f}", found["plain"], common.fmt(med["plain"]),
             common.fmt(p90["plain"]), "1.00x"],
            ["jit (compiled)", f"{jit_build_s:.1f}", found["jit"], common.fmt(med["jit"]), common.fmt(p90["jit"]),
             f"{med['jit'] / med['plain']:.2f}x"],
        ],
    )  # fmt: skip
    lines += [
        "",
        f"Largest state difference between the two solutions of a query: {gap:.1e}.",
        f"Target: median per feasible solve <= {TARGET_MEDIAN_MS:g} ms: plain {med['plain']:.2f} ms, jit "
        f"{med['jit']:.2f} ms " + ("(met with --jit)." if med["jit"] <= TARGET_MEDIAN_MS else "(**not met**)."),
    ]
    return common.finish(args, "bench_ocp_jit", lines)


if __name__ == "__main__":
    sys.exit(main())
