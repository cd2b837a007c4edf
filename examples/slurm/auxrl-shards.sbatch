#!/bin/bash
# One grid as one Slurm job array: array task K runs `auxrl submit SPEC --shard K/N`, the K-th of N parts
# (docs/cluster.md, "A Slurm cluster: one job array, one grid"). Every task records into one MLflow server,
# so the N parts are one grid there; `auxrl status GRID` shows them together.
#
#   export MLFLOW_TRACKING_URI=http://mlflow-host:5000      # one server, reachable from every node
#   export AUXRL_STORAGE_PATH=/shared/auxrl/ray_results     # Tune state, on a filesystem every node mounts
#   SPEC=experiments/paper.yaml sbatch --array=1-16 examples/slurm/auxrl-shards.sbatch
#
# Plain sbatch, not submitit: nothing but this file and a checkout of auxrl is needed on the cluster (no
# Python package on the submitting side), the array index is the shard, and it works with any Slurm and its
# usual flags (--array, --dependency, --time). submitit suits a sweep launched from Python; here the grid,
# its partition and its resume are auxrl's already.
#
# Ray: each task lets `auxrl submit` start a local Ray inside its allocation (no `ray start`): no port to
# choose (a local Ray takes free ones, so two tasks on one node do not collide), nothing left running
# when the task ends, and a shard needs no more than one node. RAY_OVERRIDE_RESOURCES sizes that Ray to
# the allocation's CPUs, not the node's (Ray reads only the root cgroup, not Slurm's); RAY_TMPDIR gives
# each task its own short session directory, removed at the end.
#
# Environment: SPEC (required), MLFLOW_TRACKING_URI, AUXRL_STORAGE_PATH (unless the spec sets
# execution.storage_path), AUXRL_SHARDS (N; default: the array's size when it is 1-N: a partial
# resubmission such as --array=3,7 must set it), AUXRL_HOME (a checkout with its .venv; default: two
# directories above this file).
#
# Time limits: at --signal's warning the script passes the signal on to auxrl as SIGINT (Ctrl-C), which
# stops the shard cleanly (runs KILLED, exit 130) before the hard kill. SIGINT, not SIGTERM: once
# `auxrl submit` has started Ray, Ray's driver handler takes SIGTERM (sys.exit, then an abort: exit 134,
# runs left RUNNING; seen with ray 2.61). Submit the same array again, at once behind this one with
# `sbatch --dependency=afterany:JOBID --array=1-N ...` or later: a task whose shard has Tune state
# (tuner.pkl) resumes it with --resume, a finished shard runs nothing, a fresh one skips trials already
# FINISHED in the store. The task's exit status is auxrl's (a stopped shard's task ends FAILED).
#
#SBATCH --job-name=auxrl-shards
#SBATCH --output=%x-%A_%a.out
#SBATCH --cpus-per-task=4
#SBATCH --time=04:00:00
#SBATCH --signal=B:TERM@120

set -u

fail() {
    echo "auxrl-shards: $*" >&2
    exit 2
}

[ -n "${SPEC:-}" ] || fail "set SPEC to the grid's spec file (SPEC=experiments/paper.yaml sbatch --array=1-N examples/slurm/auxrl-shards.sbatch)"
[ -n "${SLURM_ARRAY_TASK_ID:-}" ] || fail "not an array task: submit with sbatch --array=1-N"

if [ -n "${AUXRL_SHARDS:-}" ]; then
    shards=$AUXRL_SHARDS
elif [ "${SLURM_ARRAY_TASK_MIN:-}" = 1 ] && [ "${SLURM_ARRAY_TASK_MAX:-}" = "${SLURM_ARRAY_TASK_COUNT:-}" ]; then
    shards=$SLURM_ARRAY_TASK_COUNT
else
    fail "array ${SLURM_ARRAY_TASK_MIN:-?}-${SLURM_ARRAY_TASK_MAX:-?} (${SLURM_ARRAY_TASK_COUNT:-?} tasks) is not 1-N: set AUXRL_SHARDS=N"
fi
shard="$SLURM_ARRAY_TASK_ID/$shards"

if [ -z "${AUXRL_HOME:-}" ]; then
    # sbatch runs a copy of this file from slurmd's spool directory: the original's path is the job's Command.
    script=$(scontrol show job "$SLURM_JOB_ID" 2>/dev/null | sed -n 's/^ *Command=//p' | head -n 1)
    [ -f "$script" ] || script=$0
    AUXRL_HOME=$(cd "$(dirname "$script")/../.." && pwd)
fi
python=$AUXRL_HOME/.venv/bin/python
[ -x "$AUXRL_HOME/.venv/bin/auxrl" ] || fail "no $AUXRL_HOME/.venv/bin/auxrl: set AUXRL_HOME to a checkout with its .venv"

# The shard's Tune directory, as auxrl names it (orchestrator.rules.spec.storage_root, orchestrator.rules.shards.Shard).
state=$("$python" - "$SPEC" "$shard" <<'EOF'
import sys

from orchestrator.rules.errors import UserError
from orchestrator.rules.shards import Shard
from orchestrator.rules.spec import load_spec

try:
    spec = load_spec(sys.argv[1], check_envs=False)
    print(spec.storage_root / (spec.name + Shard.parse(sys.argv[2]).suffix()))
except UserError as err:
    sys.exit(f"auxrl-shards: {err}")
EOF
) || exit 2
resume=()
[ -f "$state/tuner.pkl" ] && resume=(--resume)

export RAY_OVERRIDE_RESOURCES="{\"CPU\": ${SLURM_CPUS_PER_TASK:-1}}"
export RAY_TMPDIR=/tmp/auxrl-ray-$SLURM_JOB_ID
mkdir -p "$RAY_TMPDIR"
trap 'rm -rf "$RAY_TMPDIR"' EXIT

echo "auxrl-shards: shard $shard of $SPEC on $(hostname) (${SLURM_CPUS_PER_TASK:-1} CPUs) ${resume[*]:-fresh}"
# bash runs a trap only between commands: auxrl runs in the background, so `wait` returns at once on a
# signal, the trap passes it on, and `wait` again collects auxrl's own exit status (127: collected).
# Job control (set -m) because without it bash starts a background command with SIGINT ignored.
set -m
"$AUXRL_HOME/.venv/bin/auxrl" submit "$SPEC" --shard "$shard" --no-progress ${resume[@]+"${resume[@]}"} &
child=$!
trap 'forwarded=1; kill -INT "$child" 2>/dev/null' TERM INT HUP
status=
while :; do
    forwarded=0
    wait "$child"
    code=$?
    [ "$code" = 127 ] && [ -n "$status" ] && break
    status=$code
    [ "$forwarded" = 1 ] || break
done
exit "$status"
