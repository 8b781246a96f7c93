"""The served p_feasible on the off-grid test set, with and without the trust rule: accepted and rejected shares.

The off-grid fixture (``tests/fixtures/offgrid.npz``: feasible queries, queries solved infeasible, queries the
generator's sound screens rejected) goes to a real server on models/ (REST raw), once per trajectory version,
since in_domain (and with it the rule) depends on the version answering. "without": the classifier's own
p_feasible (bare onnxruntime on the same queries, as the server served it before issue 26); "with": the answer's
p_feasible (``dataplane.trusted_p_feasible``: 0 where the OCP provably has no solution, below the threshold
outside in_domain). Accepted: p_feasible >= the served threshold. Goals: feasible accepted >= 99 %, infeasible
rejected >= 95 %.

    .venv/bin/python benchmarks/bench_trust.py [--versions 1 2 3] [--quick] [--write-docs]
"""

from __future__ import annotations

import sys

import common
import numpy as np

from mp_rbfn.service.clients.rest_client import RestClient
from mp_rbfn.service.core.sessions import LoadedModel
from mp_rbfn.service.registry import Registry

FIXTURE = common.REPO / "tests" / "fixtures" / "offgrid.npz"
SETS = {"feasible": "queries", "solved infeasible": "infeasible_queries", "screened": "screened_queries"}


def main(argv: list[str] | None = None) -> int:
    p = common.parser("bench_trust.py", __doc__.split("\n\n")[0] if __doc__ else "")
    p.add_argument("--versions", type=int, nargs="+", default=[1, 2, 3], help="trajectory versions of mp-rbfn")
    args = p.parse_args(argv)
    with np.load(FIXTURE) as data:
        sets = {name: data[key] for name, key in SETS.items()}
    if args.quick:
        rng = np.random.default_rng(args.seed)
        sets = {k: v[rng.choice(len(v), min(len(v), 200), replace=False)] for k, v in sets.items()}
    lines = [*common.header(sys.argv, args.quick, ["onnxruntime"])]
    with common.start_server() as server, RestClient(server.http_url) as client:
        info = client.describe(common.MODEL_NAME)["feasibility"]
        classifier = LoadedModel.load(Registry(common.MODELS_DIR).load(info["model"], info["version"]), 1)
        threshold = float(info["threshold"])
        lines += [f"Classifier {info['model']}/{info['version']}, threshold {threshold:.4f}; "
                  + ", ".join(f"{len(v)} {k}" for k, v in sets.items()) + " queries.", ""]  # fmt: skip
        rows: list[list[object]] = []
        ratios: list[str] = []
        for version in args.versions:
            answers = {k: client.predict(q, version=version) for k, q in sets.items()}
            outside = {k: int((~a.in_domain).sum()) for k, a in answers.items()}
            shares: dict[str, tuple[float, float]] = {}
            served = {k: np.asarray(a.p_feasible, dtype=np.float32) for k, a in answers.items()}
            for rule in ("without", "with"):
                accepted: dict[str, np.ndarray] = {
                    k: np.asarray(
                        (classifier.run(q.astype(np.float32)) if rule == "without" else served[k]) >= threshold
                    )
                    for k, q in sets.items()
                }
                infeasible = np.concatenate([~accepted["solved infeasible"], ~accepted["screened"]])
                shares[rule] = (float(accepted["feasible"].mean()), float(infeasible.mean()))
                rows.append([
                    f"mp-rbfn/{version}", rule, f"{accepted['feasible'].mean():.4f}",
                    f"{infeasible.mean():.4f}", f"{1 - accepted['solved infeasible'].mean():.4f}",
                    f"{1 - accepted['screened'].mean():.4f}",
                    " / ".join(str(outside[k]) for k in SETS),
                    f"{int(accepted['feasible'][~answers['feasible'].in_domain].sum())}",
                ])  # fmt: skip
            (fa0, ir0), (fa1, ir1) = shares["without"], shares["with"]
            ratios.append(f"- mp-rbfn/{version}, with / without the rule: feasible accepted {fa1 / fa0:.4f}x, "
                          f"infeasible rejected {ir1 / ir0:.4f}x")  # fmt: skip
    lines += common.table(
        ["trajectory version", "rule", "feasible accepted", "infeasible rejected", "solved infeasible rejected",
         "screened rejected", "out of domain (feasible / solved infeasible / screened)",
         "feasible accepted out of domain"],
        rows,
    )  # fmt: skip
    lines += ["", *ratios, "", "Goals: feasible accepted >= 0.99, infeasible rejected >= 0.95."]
    return common.finish(args, "bench_trust", lines)


if __name__ == "__main__":
    raise SystemExit(main())
