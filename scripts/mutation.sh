#!/usr/bin/env bash
# Mutation testing (mutmut 3) of the modules a planner's answer depends on, each against its own fast, targeted
# tests (docs/testing.md lists the modules, the scores and the surviving mutants). Not run in CI: it is slow.
#
#   scripts/mutation.sh                      # every module below
#   scripts/mutation.sh geometry registry    # some of them
#   MUTATION_CHILDREN=1 scripts/mutation.sh  # worker processes (default 2)
#
# Each module runs in its own workspace .mutation/<module>/ (a copy of mp_rbfn/, tests/ and models/ with a
# pyproject.toml that configures mutmut for that module alone), so a run never touches the checkout and modules
# can use different tests. Per module it prints mutmut's results and one line
#   SCORE <module> killed=<k> survived=<s> timeout=<t> other=<o> total=<n> score=<killed+timeout / total %>
# and leaves the workspace for `cd .mutation/<module> && ../../.venv/bin/mutmut show <mutant>` / `browse`.
# Needs mutmut: .venv/bin/pip install -c constraints.txt -e '.[mutation]'.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
MUTMUT=$ROOT/.venv/bin/mutmut
[[ -x $MUTMUT ]] || { echo "mutmut missing: .venv/bin/pip install -c constraints.txt -e '.[mutation]'" >&2; exit 2; }
CHILDREN=${MUTATION_CHILDREN:-2}

# module | file to mutate | targeted tests (space-separated) | mutant-name globs ("" = every function of the file)
MODULES=(
  "geometry|mp_rbfn/service/core/geometry.py|tests/service/core/test_geometry.py|"
  "contract|mp_rbfn/kernel/contract.py|tests/kernel/test_contract.py tests/kernel/test_contract_rules.py|"
  "kinematics|mp_rbfn/service/core/kinematics.py|tests/service/test_kinematics.py tests/service/core/test_kinematics_rules.py|"
  "registry|mp_rbfn/service/registry.py|tests/service/test_registry_policy.py|"
  "v2|mp_rbfn/service/core/v2.py|tests/service/core/test_v2.py|"
  "queries_io|mp_rbfn/kernel/queries_io.py|tests/kernel/test_queries_io.py|"
  # the OCP's boundary conditions and feasibility rule only (bounds, solve, constraint_violation, converged, the
  # fallback chain): building the NLP (dynamics, cost, solver options) is checked by the solves of
  # tests/training/test_ocp.py, too slow to run once per mutant; of those, the fallback-chain tests run here
  "ocp|mp_rbfn/training/ocp.py|tests/training/test_ocp_rules.py tests/training/test_ocp.py::test_fallback_finds_a_query_the_first_attempt_misses tests/training/test_ocp.py::test_infeasible_query_stays_infeasible_without_a_retry tests/training/test_ocp.py::test_infeasible_query_stays_infeasible_through_every_attempt|*ocp.x_converged__mutmut_* *ocp.x_solve_cold__mutmut_* *ocp.x__status_text__mutmut_* *ocp.x_cached_ocp__mutmut_* *JerkOptimalOcp*bounds__mutmut_* *JerkOptimalOcp*constraint_violation__mutmut_* *JerkOptimalOcp*__init____mutmut_* *JerkOptimalOcp*solve__mutmut_*"
)

toml_list() {  # words -> a TOML array of strings
  local out="" w
  for w in "$@"; do out+="\"$w\", "; done
  echo "[${out%, }]"
}

run_module() {
  local name=$1 file=$2 tests=$3 globs=$4
  local ws=$ROOT/.mutation/$name
  rm -rf "$ws" && mkdir -p "$ws"
  # the copy mutmut mutates and tests (no caches, no generated gRPC code: conftest-free modules need none)
  tar -C "$ROOT" --exclude=__pycache__ --exclude=.hypothesis -cf - mp_rbfn tests models | tar -C "$ws" -xf -
  # shellcheck disable=SC2086
  cat >"$ws/pyproject.toml" <<EOF
[tool.mutmut]
source_paths = ["mp_rbfn"]
only_mutate = ["$file"]
also_copy = ["models"]
pytest_add_cli_args_test_selection = $(toml_list $tests)
pytest_add_cli_args = ["-q", "-p", "no:cacheprovider", "-p", "no:randomly"]
use_git_change_detection = false

[tool.pytest.ini_options]
addopts = ""
timeout = 300
EOF
  echo "== $name: mutating $file with $tests"
  local start=$SECONDS
  # shellcheck disable=SC2086
  (cd "$ws" && nice -n 5 "$MUTMUT" run --max-children "$CHILDREN" $globs) >"$ws/run.log" 2>&1 || {
    tail -30 "$ws/run.log" >&2
    echo "mutmut failed for $name (log: $ws/run.log)" >&2
    return 1
  }
  (cd "$ws" && "$MUTMUT" results --all true) >"$ws/results.txt" 2>&1 || true
  local killed survived timeout total other listing=$ws/results.txt
  killed=$(grep -c ': killed$' "$ws/results.txt" || true)
  survived=$(grep -c ': survived$' "$ws/results.txt" || true)
  timeout=$(grep -c ': timeout$' "$ws/results.txt" || true)
  total=$(grep -cE ': [a-z ]+$' "$ws/results.txt" || true)
  if [[ -n $globs ]]; then  # count only the mutants this run selected
    local pattern
    pattern=$(printf '%s\n' $globs | sed -e 's/[.]/\\./g' -e 's/\*/.*/g' | paste -sd'|')
    listing=$ws/selected.txt
    grep -E "^ *($pattern):" "$ws/results.txt" >"$listing" || true
    killed=$(grep -c ': killed$' "$listing" || true)
    survived=$(grep -c ': survived$' "$listing" || true)
    timeout=$(grep -c ': timeout$' "$listing" || true)
    total=$(grep -cE ': [a-z ]+$' "$listing" || true)
  fi
  other=$((total - killed - survived - timeout))
  grep -E ': (survived|no tests|suspicious|skipped|segfault)$' "$listing" || true
  local score
  score=$(python3 -c "print(f'{100 * ($killed + $timeout) / max($total, 1):.1f}')")
  echo "SCORE $name killed=$killed survived=$survived timeout=$timeout other=$other total=$total score=$score% ($((SECONDS - start)) s)"
}

wanted=("$@")
status=0
for entry in "${MODULES[@]}"; do
  IFS='|' read -r name file tests globs <<<"$entry"
  if ((${#wanted[@]})) && [[ ! " ${wanted[*]} " == *" $name "* ]]; then continue; fi
  run_module "$name" "$file" "$tests" "$globs" || status=1
done
exit $status
