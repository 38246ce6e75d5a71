#!/usr/bin/env bash
# The whole check, one command: lint, the main suite on the versions a plain `pip install -e .`
# resolves, then the oracle tests and every bag test again on the oldest rosbags allowed.
#
# Two virtual environments:
#   main     the one this script runs in, when this checkout is installed in it (as CI's `pip install -e .`
#            leaves it), else .venv-test/main made with `pip install -e .`. The dev, plot and distributed
#            extras' requirements (pytest, hypothesis, ruff, pandas, matplotlib, dask) are added without
#            reinstalling the project, constrained to what is installed (the check stops if they would
#            change a version), so the versions are the ones a plain `pip install -e .` gets (show_env
#            prints them)
#   oracles  .venv-test/oracles: the test extra (ouster-sdk, octomap-python, kiss-icp) with rosbags at the
#            lower bound pyproject.toml states; ouster-sdk pins rosbags and click below the user's, so it
#            never shares the main environment, and the oldest rosbags costs no third one
# Extra arguments go to every pytest call (for example -x or -k NAME). Each call spreads its tests over
# one worker per core (pytest-xdist, JOBS=1 for one process), since most tests are one thread each;
# a worker that runs out of tests takes some of the other's (worksteal), so no core idles at the end.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=.venv-test
JOBS=${JOBS:-$(nproc)}
PYTHON=${PYTHON:-python3}
mkdir -p "$ROOT"
SECONDS=0
SELECTING=$(($# > 0))
RAN_TESTS=0
# what is still running when the script stops early (a failed install, lint) stops with it
stop_jobs() {
    local job
    for job in $(jobs -p); do
        pkill -P "$job" 2>/dev/null || true
        kill "$job" 2>/dev/null || true
    done
    rm -rf "${WARM:-}"
}
trap stop_jobs EXIT

make_env() {  # make_env DIR PIP-ARGS...: a venv at DIR with the project installed as asked
    local dir=$1
    shift
    { [ -x "$dir/bin/python" ] || "$PYTHON" -m venv "$dir"; } &&
        "$dir/bin/python" -m pip install -q --upgrade pip &&
        "$dir/bin/python" -m pip install -q "$@"
}

show_env() {  # show_env NAME DIR: the versions this environment runs, then its whole pip freeze
    local name=$1 freeze
    freeze=$("$2/bin/python" -m pip freeze)
    echo "== environment $name: $(grep -iE '^(rosbags|click|numpy|numba|h5py)==' <<<"$freeze" | tr '\n' ' ')"
    sed "s/^/   [$name] /" <<<"$freeze"
}

selected() {  # selected COMMAND...: a pytest call; with arguments given, one that matches none of its part's tests passes
    local code=0
    "$@" || code=$?
    if [ "$code" = 5 ] && [ "$SELECTING" = 1 ]; then
        echo "run_all.sh: no test of this part matches the arguments"
        return 0
    fi
    [ "$code" != 0 ] || RAN_TESTS=1
    return "$code"
}

took() {  # took WHAT: how long the check has run so far
    echo "run_all.sh: $1 after $((SECONDS / 60)) min $((SECONDS % 60)) s"
}

# pyproject.toml's facts: rosbags' lower bound, the runtime requirements, those of the named extras
pyproject() {
    "$PYTHON" - "$@" <<'PY'
import re, sys, tomllib
project = tomllib.load(open("pyproject.toml", "rb"))["project"]
if sys.argv[1] == "rosbags-floor":
    spec = next(d for d in project["dependencies"] if re.match(r"rosbags\b", d))
    print(re.search(r">=\s*([0-9][0-9.]*)", spec).group(1))
elif sys.argv[1] == "dependencies":
    print("\n".join(project["dependencies"]))
else:
    for extra in sys.argv[1:]:
        print("\n".join(project["optional-dependencies"][extra]))
PY
}
ROSBAGS_FLOOR=$(pyproject rosbags-floor)
runtime=$(pyproject dependencies)
extras=$(pyproject dev plot distributed)
mapfile -t RUNTIME_DEPS <<<"$runtime"
mapfile -t MAIN_EXTRAS <<<"$extras"

# The active virtual environment, when it has pip and this checkout installed (isolated mode: the
# working directory on sys.path would find the source whatever is installed) and is not the oracles'
if [ -n "${VIRTUAL_ENV:-}" ] && [ "$(realpath -m "$VIRTUAL_ENV")" != "$(realpath -m "$ROOT/oracles")" ] &&
    "$VIRTUAL_ENV/bin/python" -I -c "
import pathlib, sys, pip, m3ed_eval
sys.exit(pathlib.Path(m3ed_eval.__file__).resolve().parents[1] != pathlib.Path.cwd().resolve())" 2>/dev/null; then
    MAIN=$VIRTUAL_ENV
    # an install older than pyproject.toml's requirements gets them now
    "$MAIN/bin/python" -m pip install -q "${RUNTIME_DEPS[@]}"
else
    MAIN=$PWD/$ROOT/main
    make_env "$MAIN" -e .
fi

# The oracle environment installs while the main one is readied and its suite runs.
rm -f "$ROOT"/oracles.rc
(
    set +e
    make_env "$ROOT/oracles" -e '.[test]' "rosbags==$ROSBAGS_FLOOR" >"$ROOT/oracles.log" 2>&1
    echo $? >"$ROOT/oracles.rc"
) &
# The kernels compile once here into numba's cache (cache=True), not once in every pytest worker at
# once; the run needs only the runtime dependencies, so it compiles while the extras install.
WARM=$(mktemp -d)
(
    "$MAIN/bin/apgame-eval" -q synth "$WARM/warm" --scans 3 --mode 512x10 --beams 16 >/dev/null &&
        "$MAIN/bin/apgame-eval" -q run "$WARM/warm_data.h5" --rays 32 --max-range 15 --candidates 2 \
            --expected fsmi,visible-entropy --learners baseline,apg,ogd,apg-ctx,apg-median --out "$WARM/run" >/dev/null
) &
WARM_PID=$!
# held to the versions installed so far: the extras must not change what a plain install resolved
# (name==version lines only: pip takes no link, such as a package installed from a path, as a constraint)
installed=$("$MAIN/bin/python" -m pip freeze --exclude-editable)
grep -E '^[A-Za-z0-9._-]+==' <<<"$installed" >"$ROOT/main-constraints.txt" || true
if ! "$MAIN/bin/python" -m pip install -q -c "$ROOT/main-constraints.txt" "${MAIN_EXTRAS[@]}"; then
    echo "run_all.sh: the dev, plot and distributed extras need other versions than $MAIN has" >&2
    exit 1
fi
if ! wait "$WARM_PID"; then
    echo "run_all.sh: the run that compiles the kernels failed" >&2
    exit 1
fi
show_env main "$MAIN"
took "main environment ready"
"$MAIN/bin/ruff" check .
"$MAIN/bin/ruff" format --check .
PATH="$MAIN/bin:$PATH" selected "$MAIN/bin/python" -m pytest -q -n "$JOBS" --dist worksteal -m "not oracle" "$@"
took "main suite passed"

wait
if [ "$(cat "$ROOT/oracles.rc")" != 0 ]; then
    cat "$ROOT/oracles.log"
    echo "run_all.sh: could not make the oracles environment" >&2
    exit 1
fi
show_env oracles "$ROOT/oracles"
PATH="$PWD/$ROOT/oracles/bin:$PATH" APGAME_ORACLES=required selected "$ROOT/oracles/bin/python" -m pytest -q -n "$JOBS" \
    --dist worksteal -m "oracle or rosbag" "$@"
if [ "$RAN_TESTS" != 1 ]; then
    echo "run_all.sh: the arguments select no test in any part" >&2
    exit 1
fi
took "lint, main suite, and the oracles and bags on the oldest rosbags all passed"
