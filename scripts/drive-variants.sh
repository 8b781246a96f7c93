#!/usr/bin/env bash
# Drive the two shipped CommonRoad scenarios and the nine variants docs/commonroad.md names (made here with
# mp_rbfn/planner/commonroad/variants.py) with the planners given, through `mp-rbfn compare`, then plot each drive's
# margin (the smallest rectangle-to-rectangle distance to the other vehicles) and max / RMS jerk side by side.
#
#   scripts/drive-variants.sh [OUT_DIR] [PLANNERS]      default: runs/variants  mp-rbfn,mp-rbfn-a0
#
# Writes OUT_DIR/scenarios/*.xml (the variants), OUT_DIR/compare/compare.json (mp-rbfn compare's), prints its table,
# and draws OUT_DIR/margins.png. Needs scripts/setup.sh and scripts/setup-commonroad.sh; ~4 min on 2 cores for two
# planners.
set -euo pipefail
out=$(realpath -m "${1:-runs/variants}")  # before the cd: a relative OUT_DIR is the caller's
planners=${2:-mp-rbfn,mp-rbfn-a0}
# the CommonRoad interpreter as mp-rbfn compare finds it, made absolute before the cd and handed on to it
if [[ -n ${MPRBFN_COMMONROAD_PYTHON:-} ]]; then
    py=$(realpath -ms "$MPRBFN_COMMONROAD_PYTHON")
elif [[ -n ${MPRBFN_COMMONROAD_ENV:-} ]]; then
    py=$(realpath -ms "$MPRBFN_COMMONROAD_ENV/bin/python")
else
    py=$(realpath -ms "$(dirname "$0")/../.venv/commonroad/bin/python")
fi
export MPRBFN_COMMONROAD_PYTHON=$py
cd "$(dirname "$0")/.."
[[ -x "$py" ]] || { echo "no CommonRoad environment at $py: run scripts/setup-commonroad.sh" >&2; exit 2; }
make_variant=mp_rbfn/planner/commonroad/variants.py
over=tests/fixtures/scenarios/ZAM_Over-1_1_dynamic_1vehicle_10m-s.xml
junction=tests/fixtures/scenarios/ZAM_Tjunction-1_23_T-1.xml
mkdir -p "$out/scenarios"
scenarios=("$over" "$junction")
variant() {  # SRC NAME FLAGS...: one variant, written afresh (through a temporary file: never half of one)
    local src=$1 name=$2
    shift 2
    "$py" -I "$make_variant" "$src" "$out/scenarios/$name.tmp.xml" "$@"
    mv "$out/scenarios/$name.tmp.xml" "$out/scenarios/$name.xml"
    scenarios+=("$out/scenarios/$name.xml")
}
variant "$over" over101 --obstacle-speed 13 --config-id 101
variant "$over" over102 --shift-start -10 --obstacle-speed 7 --config-id 102
variant "$over" over103 --drop 10220 --config-id 103
variant "$over" over104 --add-follower 45:10 --config-id 104
variant "$over" over105 --obstacle-speed 15 --shift-start 5 --config-id 105
variant "$junction" junc123 --drop 1,5 --config-id 123
variant "$junction" junc124 --speed-factor 1.25 --shift-start 3 --config-id 124
variant "$junction" junc125 --speed-factor 0.8 --config-id 125
variant "$junction" junc126 --drop 4 --shift-start -2 --config-id 126
.venv/bin/mp-rbfn compare "${scenarios[@]}" --planners "$planners" --out "$out/compare" \
    --plot "$out/margins.png"
