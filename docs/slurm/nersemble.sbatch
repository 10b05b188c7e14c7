#!/bin/bash
# A SLURM array job for `nersemble-scan build`: array task I of N converts the subjects of shard I/N into one
# shared release folder; a dependent job packages it (manifest, card, checksums) and verifies it.
#
#   export NERSEMBLE=/shared/nersemble GEOMETRY=/shared/geometry RELEASE=/shared/release BUILD_ARGS="--light-fit env"
#   jid=$(sbatch --parsable --array=0-15 docs/slurm/nersemble.sbatch)
#   sbatch --dependency=afterok:$jid --export=ALL,STEP=package docs/slurm/nersemble.sbatch
#
# A shard with a participant whose files exist but cannot be read ends with exit 1 (it is named on stderr and
# in RELEASE/failures/): afterok then holds the package step. Re-download it and rerun that shard
# (SHARDS=N sbatch --array=I ...), or accept the failure and submit the package step yourself
# (sbatch --export=ALL,STEP=package ...): the card lists every failed participant.
#SBATCH --job-name=nersemble-scan
#SBATCH --cpus-per-task=4
#SBATCH --mem=32G
#SBATCH --time=24:00:00
#SBATCH --requeue
#SBATCH --output=%x-%A_%a.out
set -euo pipefail

: "${NERSEMBLE:?set NERSEMBLE, the NeRSemble root}"
: "${RELEASE:?set RELEASE, the shared release folder}"
NERSEMBLE_SCAN=${NERSEMBLE_SCAN:-nersemble-scan}   # e.g. "python -m nersemble_scan.cli" from a checkout
BUILD_ARGS=${BUILD_ARGS:-}                # nersemble-scan build options, the same in every task
STEP=${STEP:-shard}

if [ "$STEP" = package ]; then
    $NERSEMBLE_SCAN package "$RELEASE" --nersemble "$NERSEMBLE"
    $NERSEMBLE_SCAN verify "$RELEASE"
    exit 0
fi

: "${GEOMETRY:?set GEOMETRY, the folder of <pid>.obj/.ply meshes}"
I=${SLURM_ARRAY_TASK_ID:?submit as an array job: sbatch --array=0-N-1}
N=${SHARDS:-${SLURM_ARRAY_TASK_COUNT:?set SHARDS or submit as an array job}}
# the array task id is the shard: ids run 0..N-1 (to rerun some shards: SHARDS=N sbatch --array=3,7 ...)
if [ "$I" -ge "$N" ]; then
    echo "ERROR SLURM_ARRAY_TASK_ID $I: shard ids run 0..$((N - 1)) for $N shards (submit --array=0-$((N - 1)); to rerun some shards set SHARDS=$N or the full count)" >&2
    exit 2
fi
# without SHARDS the array's task count is the shard count only for a whole array 0..N-1: a rerun of some shards
# (--array=0,5 of 16) would run task 0 as shard 0 of 2, half of all the subjects instead of the sixteenth it
# stands for (a build writes no shard manifests: the package step cannot tell, the shard would just be another)
if [ -z "${SHARDS:-}" ]; then
    LO=${SLURM_ARRAY_TASK_MIN:-0}
    HI=${SLURM_ARRAY_TASK_MAX:-$((N - 1))}
    if [ "$LO" -ne 0 ] || [ "$((HI + 1))" -ne "$N" ]; then
        echo "ERROR SHARDS unset: this array runs $N task(s) with ids $LO..$HI, not the whole array 0..$((N - 1)), so its task count is not the shard count (to rerun some shards set SHARDS to the full count: SHARDS=16 sbatch --array=3,7 ...)" >&2
        exit 2
    fi
fi
export OPENDELIGHT_THREADS=${SLURM_CPUS_PER_TASK:-1}
export OMP_NUM_THREADS=$OPENDELIGHT_THREADS
# shellcheck disable=SC2086  # BUILD_ARGS is a list of options
$NERSEMBLE_SCAN -q build --nersemble "$NERSEMBLE" --geometry "$GEOMETRY" --out "$RELEASE" --shard "$I/$N" $BUILD_ARGS
