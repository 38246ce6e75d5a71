#!/usr/bin/env bash
# The whole check, one command: lint, the main suite on the versions a plain `pip install -e .`
# resolves, the bag tests again on the oldest rosbags allowed, and the oracle tests in their own venv.
#
# Three virtual environments under .venv-test/ (made once, refreshed on every call):
#   main    pip install -e . with the dev, plot and distributed extras (pytest, hypothesis, ruff,
#           matplotlib, dask) in one resolve: nothing in them pins a runtime dependency, so the
#           versions are the ones a plain `pip install -e .` gets (show_env prints them)
#   oldest  the same with rosbags at the lower bound pyproject.toml states
#   oracles the test extra (ouster-sdk, octomap-python), which pins rosbags and click below the user's
# Extra arguments go to every pytest call (for example -x or -k NAME). Each call spreads its tests over
# one worker per core (pytest-xdist, JOBS=1 for one process), since most tests are one thread each;
# a worker that runs out of tests takes some of the other's (worksteal), so no core idles at the end.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=.venv-test
JOBS=${JOBS:-$(nproc)}
PYTHON=${PYTHON:-python3}
mkdir -p "$ROOT"

make_env() {  # make_env NAME PIP-ARGS...: a venv with the project installed as asked
    local name=$1
    shift
    { [ -x "$ROOT/$name/bin/python" ] || "$PYTHON" -m venv "$ROOT/$name"; } &&
        "$ROOT/$name/bin/python" -m pip install -q --upgrade pip &&
        "$ROOT/$name/bin/python" -m pip install -q "$@"
}

show_env() {  # show_env NAME: the versions this environment runs, then its whole pip freeze
    local name=$1
    echo "== environment $name: $("$ROOT/$name/bin/python" -m pip freeze | grep -iE '^(rosbags|click|numpy|numba|h5py)==' | tr '\n' ' ')"
    "$ROOT/$name/bin/python" -m pip freeze | sed "s/^/   [$name] /"
}

ROSBAGS_FLOOR=$("$PYTHON" - <<'PY'
import re, tomllib
deps = tomllib.load(open("pyproject.toml", "rb"))["project"]["dependencies"]
spec = next(d for d in deps if re.match(r"rosbags\b", d))
print(re.search(r">=\s*([0-9][0-9.]*)", spec).group(1))
PY
)

make_env main -e '.[dev,plot,distributed]'
# The other two environments install (one after the other: both build the same checkout) while
# the main suite runs.
rm -f "$ROOT"/*.rc
(
    set +e
    make_env oldest -e '.[dev]' "rosbags==$ROSBAGS_FLOOR" >"$ROOT/oldest.log" 2>&1
    echo $? >"$ROOT/oldest.rc"
    make_env oracles -e '.[test]' >"$ROOT/oracles.log" 2>&1
    echo $? >"$ROOT/oracles.rc"
) &
show_env main
"$ROOT/main/bin/ruff" check .
"$ROOT/main/bin/ruff" format --check .
# The kernels compile once here into numba's cache (cache=True), not once in every pytest worker at once.
WARM=$(mktemp -d)
"$ROOT/main/bin/apgame-eval" -q synth "$WARM/warm" --scans 3 --mode 512x10 --beams 16 >/dev/null
"$ROOT/main/bin/apgame-eval" -q run "$WARM/warm_data.h5" --rays 32 --max-range 15 --candidates 2 \
    --expected fsmi,visible-entropy --learners baseline,apg,ogd,apg-ctx,apg-median --out "$WARM/run" >/dev/null
rm -rf "$WARM"
PATH="$PWD/$ROOT/main/bin:$PATH" "$ROOT/main/bin/python" -m pytest -q -n "$JOBS" --dist worksteal -m "not oracle" "$@"

wait
for name in oldest oracles; do
    if [ "$(cat "$ROOT/$name.rc")" != 0 ]; then
        cat "$ROOT/$name.log"
        echo "run_all.sh: could not make the $name environment" >&2
        exit 1
    fi
done
show_env oldest
PATH="$PWD/$ROOT/oldest/bin:$PATH" "$ROOT/oldest/bin/python" -m pytest -q -n "$JOBS" --dist worksteal -m "rosbag and not oracle" "$@"
show_env oracles
PATH="$PWD/$ROOT/oracles/bin:$PATH" APGAME_ORACLES=required "$ROOT/oracles/bin/python" -m pytest -q -n "$JOBS" --dist worksteal -m oracle "$@"
echo "run_all.sh: lint, main suite, oldest rosbags and oracles all passed"
