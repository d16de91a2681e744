#!/usr/bin/env bash
# The training loop of two revisions side by side (results/speed/side_by_side/README.md):
#
#     scripts/speed/side_by_side.sh OLD_REV PAIRS
#
# runs, PAIRS times in turn, this checkout's `train --stage 2 --preset frozen` (400 steps x 256 in bf16, two
# processes) and OLD_REV's (1600 steps x 64 in float32, two threads: the recipe before bf16 and --procs), the same
# 102400 samples each, one augmentation copy in the prefix cache, in two homes of their own that share this home's
# frozen labeled set by hard links. Each run prints its loop's samples/s; /usr/bin/time its wall seconds.
set -euo pipefail
old_rev=${1:?OLD_REV}; pairs=${2:-3}
root=$(cd "$(dirname "$0")/../.." && pwd)
home=${MINIMOTOVLA_HOME:-$root/outputs}
py=$root/.venv/bin/python
work=$(mktemp -d)
trap 'git -C "$root" worktree remove --force "$work/old" >/dev/null 2>&1 || true; rm -rf "$work"' EXIT
git -C "$root" worktree add --detach "$work/old" "$old_rev" >/dev/null
for side in old new; do
  mkdir -p "$work/home_$side/datasets/classroom"
  cp -al "$home/datasets/classroom/labeled_150" "$work/home_$side/datasets/classroom/"
done
for pair in $(seq "$pairs"); do
  echo "== pair $pair new $(date -u +%FT%TZ)"
  (cd "$root" && MINIMOTOVLA_HOME=$work/home_new /usr/bin/time -f "wall %e s" "$py" -m minimotovla train --stage 2 \
     --variant pi0 --preset frozen --seed 0 --steps 400 --cache-copies 1 --procs 2 --no-progress --force 2>&1 \
     | grep -E "samples/s|wall")
  echo "== pair $pair old $(date -u +%FT%TZ)"
  (cd "$work/old" && PYTHONPATH=$work/old MINIMOTOVLA_HOME=$work/home_old /usr/bin/time -f "wall %e s" "$py" -m minimotovla \
     train --stage 2 --variant pi0 --preset frozen --seed 0 --steps 1600 --cache-copies 1 --threads 2 --no-progress 2>&1 \
     | grep -E "samples/s|wall")
done
