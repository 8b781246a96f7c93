"""Cold OCP solves with and without the fallback chain: recall of feasible queries, time, extra cost.

Samples of the off-grid fixture (``tests/fixtures/offgrid.npz``): N of its ``queries`` (feasible: fatrop, max_iter
100, cold) and N of its ``infeasible_queries`` (fatrop did not solve them; some are feasible), optionally N feasible
MPs of a generated dataset (``--dataset DIR``: the flood fill's warm-started grid solutions, solved cold here), and
the issue's four grid queries fatrop missed. Per query, side by side in turn:

- baseline: ``solve_cold(..., fallback=False)``, one fatrop run (today's ``mp-rbfn solve``);
- chain: ``solve_cold(...)``, fatrop, then where it stalled next to a feasible point IPOPT from its iterate and
  IPOPT from the initial guess;
- reference (not with ``--no-reference``): IPOPT from the initial guess on every query of the 'infeasible' sample,
  without the chain's gate: how many feasible queries the gate leaves out.

A query is known feasible when it is a fixture/dataset feasible query or any method found it. Recall = found /
known feasible; time = the solver time summed over a query's attempts (and the whole call's wall time).

    .venv/bin/python benchmarks/bench_ocp_fallback.py [--quick] [--n 300] [--dataset data/pilot] [--write-docs]
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import common
import numpy as np

from mp_rbfn.training.ocp import cached_ocp, converged, solve_cold

FIXTURE = common.REPO / "tests" / "fixtures" / "offgrid.npz"
MAX_ITER = 100  # the solve command's default
ISSUE_QUERIES = np.array(
    [(21, 0, 54, 19, 0.48), (16, 0, 21, -11, -1.44), (17, 0, 51, 1, -0.32), (20, 0, 24, -9, -1.12)], dtype=np.float64
)
TARGET_RECALL = 0.995
TARGET_MEDIAN_MS = 3.0


@dataclass
class Run:
    feasible: bool
    solver_s: float  # summed over the attempts
    wall_s: float  # the whole call
    attempts: int
    attempt: str
    fallback_s: float  # solver time of the attempts after the first


def timed(query: np.ndarray, fallback: bool) -> Run:
    t0 = time.perf_counter()
    sol = solve_cold(query, "fatrop", MAX_ITER, fallback=fallback)
    wall = time.perf_counter() - t0
    extra = sum(a.solve_time_s for a in sol.attempts[1:])
    return Run(sol.feasible, sol.solve_time_s, wall, len(sol.attempts), sol.attempt if sol.feasible else "", extra)


def dataset_queries(path: Path, n: int, rng: np.random.Generator) -> np.ndarray:
    shards = sorted((path / "shards").glob("*.npz")) if (path / "shards").is_dir() else sorted(path.glob("*.npz"))
    parts = [np.load(s)["queries"] for s in shards]
    queries = np.concatenate(parts).astype(np.float64) if parts else np.zeros((0, 5))
    return queries[rng.choice(len(queries), min(n, len(queries)), replace=False)]


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = common.parser("bench_ocp_fallback.py", (__doc__ or "").split("\n")[0])
    p.add_argument("--n", type=int, default=300, help="queries per sample (--quick: 6)")
    p.add_argument("--dataset", type=Path, default=None, help="a generated dataset whose feasible MPs to sample too")
    p.add_argument("--no-reference", action="store_true", help="skip the ungated IPOPT reference")
    args = p.parse_args(argv)
    n = 6 if args.quick else args.n
    rng = np.random.default_rng(args.seed)
    fixture = np.load(FIXTURE)
    feas, infeas = fixture["queries"].astype(np.float64), fixture["infeasible_queries"].astype(np.float64)
    samples: dict[str, np.ndarray] = {
        "fixture feasible": feas[rng.choice(len(feas), min(n, len(feas)), replace=False)],
        "fixture 'infeasible'": infeas[rng.choice(len(infeas), min(n, len(infeas)), replace=False)],
    }
    if args.dataset is not None:
        samples[f"dataset {args.dataset.name} feasible"] = dataset_queries(args.dataset, n, rng)
    samples["the issue's 4 grid queries"] = ISSUE_QUERIES
    known_feasible_sample = {name: not name.startswith("fixture 'in") for name in samples}

    # Build every OCP before timing (the chain's IPOPT is built on first use otherwise).
    warm = samples["fixture feasible"][0]
    cached_ocp("fatrop", MAX_ITER).solve(warm)
    cached_ocp("ipopt", MAX_ITER).solve(warm)
    ref_ocp = cached_ocp("ipopt", MAX_ITER)

    results: dict[str, dict[str, list[Run]]] = {}
    reference: list[bool] = []
    for name, qs in samples.items():
        common.log(f"solving {len(qs)} queries of {name} (baseline, chain interleaved) ...")
        res: dict[str, list[Run]] = {"baseline": [], "chain": []}
        for q in qs:
            res["baseline"].append(timed(q, fallback=False))
            res["chain"].append(timed(q, fallback=True))
            if name.startswith("fixture 'in") and not args.no_reference:
                reference.append(converged(ref_ocp.solve(q)))
        results[name] = res

    lines = common.header(argv, args.quick, ["casadi"])
    lines += [
        f"fatrop max_iter {MAX_ITER}, cold start; the chain's gate: a non-converged first run with violation < 1e-4. "
        "*known feasible*: the sample's own label (fixture/dataset feasible) or found by any method here. Times are "
        "over the queries each method found, in ms: solver time summed over the attempts, and the whole call.",
        "",
    ]
    head = ["sample", "queries", "known feasible", "baseline found", "chain found", "by a fallback",
            "baseline recall", "chain recall", "reference (IPOPT, no gate) found"]  # fmt: skip
    rows = []
    recall: dict[str, tuple[float, float]] = {}
    for name, res in results.items():
        base = np.array([r.feasible for r in res["baseline"]])
        chain = np.array([r.feasible for r in res["chain"]])
        ref = np.array(reference) if name.startswith("fixture 'in") and reference else np.zeros_like(base)
        known = np.ones_like(base) if known_feasible_sample[name] else (base | chain | ref)
        k = int(known.sum())
        rb, rc = (base.sum() / k, chain.sum() / k) if k else (float("nan"), float("nan"))
        recall[name] = (rb, rc)
        by_fallback = sum(r.feasible and r.attempts > 1 for r in res["chain"])
        ref_text = f"{int(ref.sum())}" if name.startswith("fixture 'in") and reference else "—"
        rows.append([name, len(base), k, int(base.sum()), int(chain.sum()), by_fallback,
                     f"{rb:.1%}" if k else "—", f"{rc:.1%}" if k else "—", ref_text])  # fmt: skip
    lines += common.table(head, rows)

    # Population estimate over the whole fixture (its feasible and 'infeasible' parts weighted by their sizes).
    f_res, i_res = results["fixture feasible"], results["fixture 'infeasible'"]

    def share(runs: list[Run]) -> float:
        return float(np.mean([r.feasible for r in runs])) if runs else 0.0

    i_known = np.array([b.feasible or c.feasible for b, c in zip(i_res["baseline"], i_res["chain"], strict=True)])
    if reference:
        i_known |= np.array(reference)
    n_f, n_i = len(feas), len(infeas)
    hidden = n_i * float(i_known.mean()) if len(i_known) else 0.0
    pop = {m: (n_f * share(f_res[m]) + n_i * share(i_res[m])) / (n_f + hidden) for m in ("baseline", "chain")}
    lines += [
        "",
        f"Whole fixture ({n_f:,} feasible + {n_i:,} 'infeasible', estimated from the samples): about {hidden:.0f} of "
        f"the 'infeasible' queries are feasible; recall baseline {pop['baseline']:.2%}, chain {pop['chain']:.2%}.",
        "",
    ]

    # Time per feasible solve and the extra cost where nothing is found.
    def ms(runs: list[Run], attr: str, q: float) -> float:
        vals = [getattr(r, attr) for r in runs if r.feasible]
        return common.pct(vals, q)

    all_runs = {m: [r for res in results.values() for r in res[m]] for m in ("baseline", "chain")}
    held_out = [name for name in samples if known_feasible_sample[name] and not name.startswith("the issue")]
    feas_runs = {m: [r for name in held_out for r in results[name][m]] for m in ("baseline", "chain")}
    t_rows = []
    for m in ("baseline", "chain"):
        t_rows.append([m, f"{sum(r.feasible for r in feas_runs[m])}", common.fmt(ms(feas_runs[m], "solver_s", 50)),
                       common.fmt(ms(feas_runs[m], "solver_s", 90)), common.fmt(ms(feas_runs[m], "wall_s", 50)),
                       common.fmt(ms(all_runs[m], "solver_s", 50))])  # fmt: skip
    med_b, med_c = ms(feas_runs["baseline"], "solver_s", 50), ms(feas_runs["chain"], "solver_s", 50)
    lines += [f"Over the held-out feasible samples ({', '.join(held_out)}; not the issue's hand-picked queries):", ""]
    lines += common.table(["method", "found", "median solver ms", "p90 solver ms", "median wall ms",
                           "median ms, found queries of all samples"], t_rows)  # fmt: skip
    # Truly infeasible as far as we know: no method found them.
    none_found = [
        (b, c)
        for j, (b, c) in enumerate(zip(i_res["baseline"], i_res["chain"], strict=True))
        if not (b.feasible or c.feasible or (reference and reference[j]))
    ]
    extra_ms = 1e3 * float(np.mean([c.fallback_s for _, c in none_found])) if none_found else float("nan")
    noise_ms = 1e3 * float(np.mean([c.solver_s - b.solver_s for b, c in none_found])) if none_found else float("nan")
    base_inf_ms = 1e3 * float(np.mean([b.solver_s for b, _ in none_found])) if none_found else float("nan")
    retried = sum(c.attempts > 1 for _, c in none_found)
    rescued = [c for res in results.values() for c in res["chain"] if c.feasible and c.attempts > 1]
    fallback_ms = [1e3 * c.fallback_s for c in rescued]
    rb_all = recall["fixture feasible"][0]
    lines += [
        "",
        f"Median per feasible solve, chain / baseline: {med_c / med_b:.2f}x ({med_c:.2f} vs {med_b:.2f} ms).",
        f"Truly infeasible ('infeasible' sample, found by no method): {len(none_found)} queries, {retried} retried; "
        f"extra cost of the chain (its fallback attempts) {extra_ms:.2f} ms per query on a baseline of "
        f"{base_inf_ms:.1f} ms ({(extra_ms / base_inf_ms if base_inf_ms else float('nan')):.3f}x; chain minus baseline "
        f"as timed, noise included: {noise_ms:+.2f} ms).",
        f"A rescue by the fallback costs {np.median(fallback_ms) if fallback_ms else float('nan'):.1f} ms on top of "
        f"the first run (median of {len(fallback_ms)}).",
    ]
    worst_chain = min(rc for _, rc in recall.values() if np.isfinite(rc))
    lines += [
        f"Targets: recall >= {TARGET_RECALL:.1%} on every sample: lowest chain recall {worst_chain:.1%} "
        + ("(met)" if worst_chain >= TARGET_RECALL else "(**not met**)")
        + f" (baseline on the fixture's feasible sample {rb_all:.1%}); median per feasible solve <= "
        f"{TARGET_MEDIAN_MS:g} ms: {med_c:.2f} ms " + ("(met)." if med_c <= TARGET_MEDIAN_MS else "(**not met**)."),
    ]
    return common.finish(args, "bench_ocp_fallback", lines)


if __name__ == "__main__":
    sys.exit(main())
