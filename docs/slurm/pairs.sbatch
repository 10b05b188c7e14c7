#!/bin/bash
# A SLURM array job for `datagen pairs`: array task I of N produces shard I/N into one shared --out; a second,
# dependent job merges the shard manifests and verifies the set (docs/scale.md, "SLURM").
#
#   export OUT=/shared/run1 HDRI=/shared/hdri_lib SOURCE=scans PAIR_ARGS="--scans /shared/scans --per-scan 8"
#   jid=$(sbatch --parsable --array=0-15 docs/slurm/pairs.sbatch)
#   sbatch --dependency=afterok:$jid --export=ALL,STEP=merge docs/slurm/pairs.sbatch
#
# Every array task must use the same options (they make one plan; a shard of another plan is refused at
# merge). A preempted or failed task is rerun with the same command (`--requeue` or sbatch again): it
# resumes, skipping what it published. OUT, HDRI and the inputs must be on a file system all nodes share.
#SBATCH --job-name=opendelight-pairs
#SBATCH --cpus-per-task=4
#SBATCH --mem=16G
#SBATCH --time=24:00:00
#SBATCH --requeue
#SBATCH --output=%x-%A_%a.out
set -euo pipefail

: "${OUT:?set OUT, the shared output folder}"
: "${HDRI:?set HDRI, the HDRI library (datagen hdri index)}"
SOURCE=${SOURCE:-scans}                 # scans | olat | analytic
PAIR_ARGS=${PAIR_ARGS:-}                # the source's own options, the same in every task
DATAGEN=${DATAGEN:-datagen}             # e.g. "python -m datagen.cli" from a checkout
STEP=${STEP:-shard}

if [ "$STEP" = merge ]; then
    $DATAGEN manifest merge "$OUT"
    $DATAGEN manifest verify "$OUT"
    exit 0
fi

I=${SLURM_ARRAY_TASK_ID:?submit as an array job: sbatch --array=0-N-1}
N=${SHARDS:-${SLURM_ARRAY_TASK_COUNT:?set SHARDS or submit as an array job}}
# the array task id is the shard: ids run 0..N-1 (to rerun some shards: SHARDS=N sbatch --array=3,7 ...)
if [ "$I" -ge "$N" ]; then
    echo "ERROR SLURM_ARRAY_TASK_ID $I: shard ids run 0..$((N - 1)) for $N shards (submit --array=0-$((N - 1)); to rerun some shards set SHARDS=$N or the full count)" >&2
    exit 2
fi
# without SHARDS the array's task count is the shard count only for a whole array 0..N-1: a rerun of some shards
# (--array=3,7 of 16) would run them as shards of 2 and the merge would meet -of-002 beside -of-016 manifests
if [ -z "${SHARDS:-}" ]; then
    LO=${SLURM_ARRAY_TASK_MIN:-0}
    HI=${SLURM_ARRAY_TASK_MAX:-$((N - 1))}
    if [ "$LO" -ne 0 ] || [ "$((HI + 1))" -ne "$N" ]; then
        echo "ERROR SHARDS unset: this array runs $N task(s) with ids $LO..$HI, not the whole array 0..$((N - 1)), so its task count is not the shard count (to rerun some shards set SHARDS to the full count: SHARDS=16 sbatch --array=3,7 ...)" >&2
        exit 2
    fi
fi
# a rerun that no array variable can tell from a whole array (--array=0,1 of 16 without SHARDS: ids 0..1, 2 tasks)
# meets the shard manifests the first run published under another count; `datagen pairs --shard I/N` refuses
# the same (datagen.pairs.run.check_shard_count, for plain --shard and Ray runs too): this check names the
# SHARDS fix before the task starts
for m in "$OUT"/manifest.shard-*-of-*.parquet; do
    [ -e "$m" ] || continue
    M=${m##*-of-}
    M=$((10#${M%.parquet}))
    if [ "$M" -ne "$N" ]; then
        echo "ERROR $m: OUT holds shards of $M, this task would write shard $I of $N (to rerun some shards set SHARDS=$M)" >&2
        exit 2
    fi
done
# the renderers use as many threads as SLURM gave this task (not every core of the node)
export OPENDELIGHT_THREADS=${SLURM_CPUS_PER_TASK:-1}
export OMP_NUM_THREADS=$OPENDELIGHT_THREADS
# shellcheck disable=SC2086  # PAIR_ARGS is a list of options
$DATAGEN -q pairs "$SOURCE" --hdri "$HDRI" --out "$OUT" --shard "$I/$N" --no-progress $PAIR_ARGS
