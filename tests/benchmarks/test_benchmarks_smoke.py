"""Each benchmark script's ``--quick`` mode runs once (real servers on loopback) and prints the figures it promises.

About a minute in all on 2 busy cores; deselect with ``-m "not benchmarks"``.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
BENCH = REPO / "benchmarks"
RATIO = re.compile(r"\d+\.\d+x")

# script -> strings its --quick output must contain (table heads, rows and the ratios against its baseline)
EXPECTED: dict[str, list[str]] = {
    "bench_inference": ["| trajectories | threads | ort median", "| 50 | 1 |", "| 1,000 | 2 |", "ort/torch", "ort/gemm",
                        "Fixed cost of a call", "onnxruntime's profile"],
    "bench_graph": ["| trajectories | threads | traced | folded |", "| 50 | 1 |", "| 1,000 | 2 |",
                    "best folded / gemm (ort)", "folded, as served", "Target: folded, as served, 1,000 queries"],
    "bench_quantisation": ["| fp32 (served) |", "| fp32, rank-48 head, quadratic front |", "added position, mean [m]",
                           "Target: a variant at"],
    "bench_spinning": ["`session.intra_op.allow_spinning`", "| 1 (default, the server's) |", "| 0 |",
                       "Spinning on / off"],
    "bench_serialisation": ["| JSON: server encode (orjson numpy) |", "| raw: server decode", "| gRPC: client decode",
                            "JSON's four steps"],
    "bench_rest": ["| rest-json | 50 |", "| rest-client | 1,000 |", "| rest-binary | 50 |", "p50 / bare",
                   "GET /v1/models", "Target: REST p50"],
    "bench_grpc": ["| grpc-unary | 50 |", "| grpc-stream | 1,000 |", "health Check", "| trajectories/s |",
                   "| stream / bare ort |"],
    "bench_batching": ["| rest-binary | 1 | on |", "| rest-binary | 4 | off |", "| grpc-unary | 4 | on |",
                       "with/without batching"],
    "bench_ocp": ["| naive Opti + IPOPT |", "| ours fatrop |", "| ours ipopt |", "speed ratio naive/ours"],
    "bench_ocp_jit": ["| plain (CasADi's virtual machine) |", "| jit (compiled) |", "Largest state difference",
                      "Target: median per feasible solve"],
    "bench_ocp_fallback": ["| fixture feasible |", "| fixture 'infeasible' |", "| the issue's 4 grid queries |",
                           "| chain |", "Median per feasible solve, chain / baseline", "extra cost of the chain"],
    "bench_trust": ["| trajectory version | rule | feasible accepted |", "| mp-rbfn/3 | without |",
                    "| mp-rbfn/3 | with |", "Goals: feasible accepted >= 0.99"],
    "bench_versions": ["| version | threads | queries | median [ms] | ratio to first |", "| mp-rbfn/1 | 2 | 500 |"],
    "bench_load": ["| rest-binary | 1 |", "| rest-binary | 128 |", "| grpc-unary | 32 |", "req/s at concurrency 128",
                   "| peak above idle (VmHWM) |", "| gRPC health p99, idle / during |"],
    "bench_floor": ["| rest-json | 1 |", "| grpc-stream | 50 |", "server / floor p50", "floor's answers equal the "
                    "server's byte for byte: yes", "Target: every route <= 1.25x its floor"],
    "bench_request_cpu": ["| rest-json | 1 |", "| grpc-stream | 1 |", "before / after (lowest)",
                          "| v3 (onnxruntime) | 1 |", "| kinematic check | 1 |"],
    "bench_checks": ["| demo overtake | whole grid |", "| demo junction | grid cut to the road |",
                     "before / after (median per step)", "| same |"],
    "bench_step": ["| overtake (shipped) | this checkout |", "| demo junction | this checkout |", "p99 / 50 ms",
                   "Where a step goes", "| checks_costs |", "Target: step p99 <= 50 ms"],
    "bench_generate": ["| feasible MPs |", "feasible MPs per second", "projected whole grid", "full-occupancy"],
}  # fmt: skip

pytestmark = pytest.mark.benchmarks


def run(script: str, *args: str) -> str:
    proc = subprocess.run(
        [sys.executable, str(BENCH / f"{script}.py"), "--quick", *args],
        cwd=REPO, capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout


def _commonroad() -> bool:
    from mp_rbfn.planner.commonroad import bridge

    try:
        bridge.commonroad_python()
    except bridge.CommonRoadError:
        return False
    return True


def test_every_script_is_covered() -> None:
    assert {p.stem for p in BENCH.glob("bench_*.py")} == set(EXPECTED)


@pytest.mark.timeout(200)
@pytest.mark.parametrize("script", sorted(EXPECTED))
def test_quick(script: str) -> None:
    if script == "bench_ocp_jit" and shutil.which("gcc") is None:
        pytest.skip("no gcc: the OCP's JIT needs a C compiler")
    if script == "bench_step" and not _commonroad():
        pytest.skip("no CommonRoad environment (scripts/setup-commonroad.sh): bench_step drives CommonRoad scenarios")
    out = run(script)
    missing = [s for s in EXPECTED[script] if s not in out]
    assert not missing, f"{script} --quick printed no {missing}:\n{out}"
    assert out.startswith("- Command: `"), out[:200]
    assert "quick mode" in out
    if script not in ("bench_generate", "bench_serialisation"):
        assert RATIO.search(out), f"{script}: no ratio measured against its baseline:\n{out}"


def test_help() -> None:
    for script in EXPECTED:
        proc = subprocess.run([sys.executable, str(BENCH / f"{script}.py"), "--help"], capture_output=True, text=True)
        assert proc.returncode == 0 and "--quick" in proc.stdout and "--write-docs" in proc.stdout, script


@pytest.mark.timeout(200)
def test_write_docs_replaces_only_its_block(tmp_path: Path) -> None:
    docs = tmp_path / "benchmarks.md"
    shutil.copy(REPO / "docs" / "benchmarks.md", docs)
    before = docs.read_text()
    begin, end = "<!-- begin bench_spinning -->", "<!-- end bench_spinning -->"
    assert before.count(begin) == before.count(end) == 1
    out = run("bench_spinning", "--write-docs", "--docs", str(docs))
    after = docs.read_text()
    assert after.split(begin)[0] == before.split(begin)[0]
    assert after.split(end)[1] == before.split(end)[1]
    assert out.strip() in after.split(begin)[1].split(end)[0]
