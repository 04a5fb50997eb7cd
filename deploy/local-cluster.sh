#!/usr/bin/env bash
# A Ray head and an MLflow server on this machine, for `ray job submit`, stopped without touching any other Ray.
#
#   deploy/local-cluster.sh up       generate Ray's auth token if there is none, start both on free ports
#   deploy/local-cluster.sh status   what runs, on which ports
#   deploy/local-cluster.sh down     stop only the head and the server that `up` started
#
# State: $JSONWALKER_CLUSTER_DIR (default ./.local-cluster): env (the addresses, ports and pids, to source),
# the MLflow store (mlflow.db, mlartifacts/) and the logs. Ray's own files go to a fresh short --temp-dir
# under /tmp (Ray's socket paths must fit 107 bytes); `down` stops the head (`ray start --block`) with
# SIGTERM, then every process whose command line names that dir, so it never reaches another Ray (`ray stop`
# stops every Ray on the machine). Ports: free ones, unless RAY_PORT, DASHBOARD_PORT, AGENT_PORT,
# AGENT_GRPC_PORT, METRICS_PORT, RUNTIME_ENV_AGENT_PORT, CLIENT_PORT or MLFLOW_PORT is set (refused if
# taken). ray and mlflow come from $VENV (default: the checkout's .venv); the head's PATH starts there, so a
# job's `jsonwalker` is the venv's. RAY_START_ARGS: more `ray start` options (e.g. "--num-cpus=2").
# The MLflow server runs MLFLOW_WORKERS (2) workers and none of MLflow's server-side jobs (GenAI scorers,
# unused here; MLFLOW_SERVER_ENABLE_JOB_EXECUTION=true for them): on 2 cores it starts in far less time.
set -euo pipefail

REPO=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
VENV=${VENV:-$REPO/.venv}
STATE=${JSONWALKER_CLUSTER_DIR:-$PWD/.local-cluster}
PORTS=(RAY_PORT DASHBOARD_PORT AGENT_PORT AGENT_GRPC_PORT METRICS_PORT RUNTIME_ENV_AGENT_PORT CLIENT_PORT MLFLOW_PORT)

die() { echo "local-cluster: $*" >&2; exit 1; }

alive() { [[ -n ${1:-} ]] && kill -0 "$1" 2>/dev/null; }

listening() { (exec 3<>"/dev/tcp/127.0.0.1/$1") 2>/dev/null; }

# Pids of the processes whose command line names $1 (pure bash: no helper process of ours can match).
naming() {
    local p args
    for p in /proc/[0-9]*; do
        mapfile -d '' args < "$p/cmdline" 2>/dev/null || continue
        [[ "${args[*]:-}" == *"$1"* ]] && echo "${p#/proc/}"
    done
    return 0
}

# NAME=PORT for each of PORTS: the one set in the environment if free, else a free one (all distinct).
pick_ports() {
    local given=()
    for name in "${PORTS[@]}"; do given+=("$name=${!name:-}"); done
    "$VENV/bin/python" - "${given[@]}" <<'EOF'
import socket, sys
held, out = [], []
for item in sys.argv[1:]:
    name, _, want = item.partition("=")
    s = socket.socket()
    try:
        s.bind(("", int(want) if want else 0))
    except OSError as e:
        sys.exit(f"local-cluster: {name}={want} is taken ({e.strerror}): another process (another Ray?) "
                 f"listens there; unset {name} for a free port, or pick another")
    held.append(s)
    out.append(f"{name}={s.getsockname()[1]}")
print("\n".join(out))
EOF
}

wait_for() {  # wait_for WHAT PORT PID LOG: until PORT accepts connections, while PID lives, up to 180 s
    local end=$((SECONDS + 180))
    until listening "$2"; do
        alive "$3" || { echo "local-cluster: $1 exited (log: $4)" >&2; tail -n 20 "$4" >&2; return 1; }
        ((SECONDS < end)) || { echo "local-cluster: $1 not listening on $2 after 180 s (log: $4)" >&2; return 1; }
        sleep 1
    done
}

write_env() {
    {
        echo "# written by deploy/local-cluster.sh up: source it before ray job submit (RAY_API_SERVER_ADDRESS)"
        echo "export RAY_API_SERVER_ADDRESS=http://127.0.0.1:$DASHBOARD_PORT"
        echo "export MLFLOW_TRACKING_URI=http://127.0.0.1:$MLFLOW_PORT"
        echo "JW_RAY_GCS=127.0.0.1:$RAY_PORT"
        echo "JW_RAY_TEMP=$temp"
        echo "JW_HEAD_PID=$head"
        echo "JW_MLFLOW_PID=${server:-}"
        echo "$ports"
    } >"$STATE/env"
}

# Start the head; 0 once it says "Ray runtime started.", 1 if it exits first, 2 if that was Ray's fixed
# 15 s wait for its agents (ray-project/ray#65983: on a loaded machine the raylet gives up on them).
start_head() {
    temp=$(mktemp -d /tmp/jwray-XXXXXX)
    # shellcheck disable=SC2086
    PATH="$VENV/bin:$PATH" setsid "$VENV/bin/ray" start --head --block --disable-usage-stats --temp-dir="$temp" \
        --port="$RAY_PORT" --dashboard-host=127.0.0.1 --dashboard-port="$DASHBOARD_PORT" \
        --dashboard-agent-listen-port="$AGENT_PORT" --dashboard-agent-grpc-port="$AGENT_GRPC_PORT" \
        --metrics-export-port="$METRICS_PORT" --runtime-env-agent-port="$RUNTIME_ENV_AGENT_PORT" \
        --ray-client-server-port="$CLIENT_PORT" ${RAY_START_ARGS:-} >"$STATE/head.log" 2>&1 </dev/null &
    head=$!
    write_env
    local end=$((SECONDS + 240))
    until grep -qs "Ray runtime started" "$STATE/head.log"; do
        if ! alive "$head"; then
            grep -qs "Timed out waiting for file" "$temp"/session_*/logs/raylet.out && return 2
            return 1
        fi
        ((SECONDS < end)) || { echo "local-cluster: the Ray head did not start in 240 s" >&2; return 1; }
        sleep 1
    done
}

up() {
    [[ -x $VENV/bin/ray && -x $VENV/bin/mlflow ]] || die "no ray/mlflow in $VENV/bin (make the venv: see docs/getting-started.md, or set VENV)"
    if [[ -f $STATE/env ]]; then
        # shellcheck disable=SC1091
        (source "$STATE/env"; alive "$JW_HEAD_PID") && die "already up ($STATE/env); run: $0 down"
        (down) >/dev/null
    fi
    mkdir -p "$STATE"
    STATE=$(cd "$STATE" && pwd)
    ports=$(pick_ports) || exit 1
    eval "$ports"
    "$VENV/bin/ray" get-auth-token --generate >/dev/null    # ~/.ray/auth_token, kept if there is one
    local attempt rc
    for attempt in 1 2 3; do
        rc=0
        start_head || rc=$?
        ((rc == 0)) && break
        (down) >/dev/null
        if ((rc == 2 && attempt < 3)); then
            echo "local-cluster: the raylet gave up waiting for its agents (Ray's fixed 15 s; the machine is busy): starting again" >&2
            continue
        fi
        tail -n 20 "$STATE/head.log" >&2
        ((rc == 2)) && die "the Ray head did not start: its raylet timed out waiting for the dashboard agent 3 times (a busy machine; ray-project/ray#65983)"
        die "the Ray head did not start (log above: $STATE/head.log)"
    done
    if ! wait_for "the Ray dashboard" "$DASHBOARD_PORT" "$head" "$STATE/head.log" \
        || ! wait_for "the dashboard agent" "$AGENT_PORT" "$head" "$STATE/head.log"; then
        down >/dev/null
        die "the Ray head did not start its job API (logs: $temp/session_latest/logs)"
    fi
    local agent_log=$temp/session_latest/logs/dashboard_agent.log
    if grep -qs "Failed to start HTTP server" "$agent_log"; then
        down >/dev/null
        die "the dashboard agent could not listen on $AGENT_PORT (see $agent_log): jobs would fail with \"No available agent to submit job\""
    fi
    MLFLOW_SERVER_ENABLE_JOB_EXECUTION=${MLFLOW_SERVER_ENABLE_JOB_EXECUTION:-false} \
        setsid "$VENV/bin/mlflow" server --backend-store-uri "sqlite:///$STATE/mlflow.db" \
        --artifacts-destination "$STATE/mlartifacts" --host 127.0.0.1 --port "$MLFLOW_PORT" \
        --workers "${MLFLOW_WORKERS:-2}" >"$STATE/mlflow.log" 2>&1 </dev/null &
    server=$!
    write_env
    if ! wait_for "the MLflow server" "$MLFLOW_PORT" "$server" "$STATE/mlflow.log"; then
        down >/dev/null
        die "the MLflow server did not start"
    fi
    echo "Ray head     127.0.0.1:$RAY_PORT (pid $head, temp dir $temp)"
    echo "dashboard    http://127.0.0.1:$DASHBOARD_PORT (the job API; its agent on $AGENT_PORT)"
    echo "MLflow       http://127.0.0.1:$MLFLOW_PORT (pid $server, store $STATE/mlflow.db)"
    echo "next         source $STATE/env && $VENV/bin/ray job submit --working-dir . \\"
    echo "               --runtime-env-json '{\"env_vars\": {\"MLFLOW_TRACKING_URI\": \"'\$MLFLOW_TRACKING_URI'\"}}' \\"
    echo "               -- jsonwalker train --config configs/smoke.yaml"
    echo "stop         $0 down"
}

stop_pids() {  # stop_pids SIGNAL_FIRST PID...: SIGNAL_FIRST, up to 20 s, then SIGKILL
    local sig=$1; shift
    (($#)) || return 0
    kill "-$sig" "$@" 2>/dev/null || true
    local end=$((SECONDS + 20)) left
    while ((SECONDS < end)); do
        left=()
        for p in "$@"; do alive "$p" && left+=("$p"); done
        ((${#left[@]})) || return 0
        sleep 1
    done
    kill -KILL "${left[@]}" 2>/dev/null || true
}

down() {
    [[ -f $STATE/env ]] || { echo "local-cluster: nothing up ($STATE/env does not exist)"; return 0; }
    # shellcheck disable=SC1091
    source "$STATE/env"
    [[ $JW_RAY_TEMP == /tmp/jwray-* ]] || die "$STATE/env: JW_RAY_TEMP=$JW_RAY_TEMP is not a dir up made"
    if alive "$JW_HEAD_PID"; then
        kill -TERM "$JW_HEAD_PID"            # `ray start --block` shuts its node down on SIGTERM
        local end=$((SECONDS + 60))
        while alive "$JW_HEAD_PID" && ((SECONDS < end)); do sleep 1; done
    fi
    mapfile -t rest < <(naming "$JW_RAY_TEMP")
    stop_pids TERM "${rest[@]}"
    if [[ -n $JW_MLFLOW_PID ]]; then              # its process group (setsid): the server and its workers
        kill -TERM -- "-$JW_MLFLOW_PID" 2>/dev/null || true
        local end=$((SECONDS + 20))
        while kill -0 -- "-$JW_MLFLOW_PID" 2>/dev/null && ((SECONDS < end)); do sleep 1; done
        kill -KILL -- "-$JW_MLFLOW_PID" 2>/dev/null || true
    fi
    mapfile -t rest < <(naming "$JW_RAY_TEMP")
    ((${#rest[@]} == 0)) || die "still running, naming $JW_RAY_TEMP: ${rest[*]}"
    rm -rf "$JW_RAY_TEMP" "$STATE/env"
    echo "stopped the Ray head (pid $JW_HEAD_PID, $JW_RAY_TEMP) and the MLflow server (pid $JW_MLFLOW_PID); the store stays in $STATE"
}

status() {
    [[ -f $STATE/env ]] || { echo "down ($STATE/env does not exist)"; return 0; }
    # shellcheck disable=SC1091
    source "$STATE/env"
    local h=stopped m=stopped
    alive "$JW_HEAD_PID" && h=running
    alive "$JW_MLFLOW_PID" && m=running
    echo "Ray head   $h (pid $JW_HEAD_PID, GCS $JW_RAY_GCS, dashboard $RAY_API_SERVER_ADDRESS, temp dir $JW_RAY_TEMP)"
    echo "MLflow     $m (pid $JW_MLFLOW_PID, $MLFLOW_TRACKING_URI)"
}

case ${1:-} in
    up) up ;;
    down) down ;;
    status) status ;;
    *) echo "usage: $0 up|status|down   (state in \$JSONWALKER_CLUSTER_DIR, default ./.local-cluster)" >&2; exit 2 ;;
esac
