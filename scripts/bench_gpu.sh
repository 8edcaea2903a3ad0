#!/usr/bin/env bash
# One-shot GPU benchmark (issue 15): world-steps/s at B = 4,096 ... 262,144, QP µs/QP at B = 65,536 and
# training env-steps/s for the CVaR-BF actor, on CUDA, in under 5 minutes; the tables go to one file.
#
#     bash scripts/bench_gpu.sh [--smoke] [OUTPUT]     (OUTPUT defaults to bench_gpu.md)
#
# --smoke runs every section on the CPU with tiny sizes (a check of the script, not a measurement).
# Without it the script stops with a message when torch sees no CUDA device. Each section has a time
# limit; one that fails or runs out says so in the file and the others still run.
set -uo pipefail

smoke=0
output=bench_gpu.md
for arg in "$@"; do
    case "$arg" in
        --smoke) smoke=1 ;;
        -h|--help) sed -n '2,9p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        -*) echo "bench_gpu.sh: unknown option $arg (see --help)" >&2; exit 2 ;;
        *) output=$arg ;;
    esac
done
cd "$(dirname "$0")/.." || exit 1
python=${PYTHON:-python}

if [ "$smoke" = 1 ]; then
    device=cpu
    world_sfm=(4 16); world_orca=(4); world_seconds=0.2; min_steps=3
    qp_batch=256; train_envs=64; train_iterations=1; limit_world=300; limit_qp=300; limit_train=300
else
    if ! "$python" -c "import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)"; then
        echo "bench_gpu.sh: no CUDA device is visible to torch (torch.cuda.is_available() is False);" \
             "run it on a GPU machine, or use --smoke to check the script on the CPU" >&2
        exit 1
    fi
    device=cuda
    world_sfm=(4096 16384 65536 262144); world_orca=(4096 16384); world_seconds=2; min_steps=10
    qp_batch=65536; train_envs=65536; train_iterations=2; limit_world=130; limit_qp=50; limit_train=100
fi

log="${output%.md}.log"
: >"$log"
describe=$("$python" - "$device" <<'EOF'
import subprocess, sys, torch
device = sys.argv[1]
name = torch.cuda.get_device_name(0) if device == "cuda" else "CPU (smoke run, not a measurement)"
try:
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
except OSError:
    commit = "?"
print(f"device {device}: {name}; torch {torch.__version__}; commit {commit or '?'}")
EOF
)
{
    echo "# GPU benchmark ($(date -u '+%Y-%m-%d %H:%M UTC'))"
    echo
    echo "$describe"
} >"$output"

# section TITLE LIMIT_S COMMAND...: the command's stdout under a heading; its stderr to the log
section() {
    local title=$1 limit=$2
    shift 2
    echo "bench_gpu.sh: $title" >&2
    printf '\n## %s\n\n`%s`\n\n' "$title" "$*" >>"$output"
    local start=$SECONDS
    timeout "$limit" "$@" >>"$output" 2>>"$log"
    local status=$?
    if [ $status = 124 ]; then
        printf '\n(stopped after the %s s limit of this section)\n' "$limit" >>"$output"
    elif [ $status != 0 ]; then
        printf '\n(failed with exit status %s; see %s)\n' "$status" "$log" >>"$output"
    fi
    printf '\n(%s s)\n' $((SECONDS - start)) >>"$output"
}

section "World-steps/s, 20 SFM pedestrians" "$limit_world" \
    "$python" scripts/bench_world.py --device "$device" --pedestrian-policy sfm --batch-sizes "${world_sfm[@]}" \
    --seconds "$world_seconds" --min-steps "$min_steps"
section "World-steps/s, 20 ORCA pedestrians" "$limit_world" \
    "$python" scripts/bench_world.py --device "$device" --pedestrian-policy orca --batch-sizes "${world_orca[@]}" \
    --seconds "$world_seconds" --min-steps "$min_steps"

qp_help=$("$python" scripts/bench_qp.py --help 2>/dev/null)
if grep -q -- "--device" <<<"$qp_help"; then
    qp_args=(--device "$device" --batch-sizes "$qp_batch" --rows 7 35)
    grep -q -- "--solvers" <<<"$qp_help" && qp_args+=(--solvers torch)
    section "QP µs per QP (n = 2), B = $qp_batch" "$limit_qp" "$python" scripts/bench_qp.py "${qp_args[@]}"
else
    printf '\n## QP µs per QP\n\n(skipped: scripts/bench_qp.py has no --device option yet)\n' >>"$output"
fi

section "Training env-steps/s, CVaR-BF actor, $train_envs robots" "$limit_train" \
    "$python" scripts/bench_train.py --device "$device" --methods cvar_bf --num-envs "$train_envs" \
    --iterations "$train_iterations" --concurrent 1

echo "bench_gpu.sh: tables in $output (stderr of the benchmarks in $log)" >&2
