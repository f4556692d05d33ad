#!/usr/bin/env bash
# The paper's Tables 2 and 3 on a pipeline.sh work folder: the three architectures (linear, MLP, U-Net)
# and the four loss ablations, trained on the training shots and scored on the test shots in one table;
# also the U-Net without its closed-form start (the paper's network alone, from zero).
#
#   bash examples/ablations.sh [WORK_DIR [EPOCHS]]     (default: out/demo, every model trained to convergence)
#
# EPOCHS: train each network for exactly that many epochs instead (a quick run; not converged).
# WORK_DIR is what examples/pipeline.sh made: canonical.zarr, train.shots, test.shots (residuals stores,
# one per line) and soma/ (the U-Net with all energies, reused as the reference row).
# Writes WORK_DIR/ablations/<name>/ (models), ablations.csv and ablations.json; the table goes to stderr.
set -euo pipefail
WORK="${1:-out/demo}"
EPOCHS="${2:-}"
length=()
[ -n "$EPOCHS" ] && length=(--epochs "$EPOCHS")
for f in canonical.zarr train.shots test.shots; do
    [ -e "$WORK/$f" ] || { echo "ablations: $WORK/$f is missing: run examples/pipeline.sh first" >&2; exit 2; }
done
mapfile -t train_stores <"$WORK/train.shots"
mapfile -t test_stores <"$WORK/test.shots"
mkdir -p "$WORK/ablations"

# the markers pipeline.sh holds out of soma and the linear baseline, so that every row is comparable
held_out=(--holdout-markers 0.1 --seed 0)
JOBS="${SOMA_JOBS:-$(nproc)}"   # trainings at once, one torch thread each (the models do not depend on it)
train() {  # name, then soma train options; runs in the background, at most JOBS at a time
    local name="$1"; shift
    while [ "$(jobs -rp | wc -l)" -ge "$JOBS" ]; do wait -n; done
    soma --quiet train "${train_stores[@]}" --bind "$WORK/canonical.zarr" "${held_out[@]}" \
        ${length[@]+"${length[@]}"} "$@" -o "$WORK/ablations/$name" --force >"$WORK/ablations/$name.json" &
}
reference="$WORK/soma"
if [ ! -f "$reference/config.json" ] || [ -n "$EPOCHS" ]; then
    train unet --arch unet
    reference="$WORK/ablations/unet"
fi
train linear --arch linear      # Table 2
train mlp --arch mlp
train unet-from-zero --arch unet --no-linear-start   # the paper's network alone
train no-physics --ablate physics     # Table 3
train no-vector --ablate vector
train no-bi-stretch --ablate bi-stretch
train no-vol --ablate vol
while [ "$(jobs -rp | wc -l)" -gt 0 ]; do wait -n || exit 1; done

compare=()
for name in linear mlp unet-from-zero no-physics no-vector no-bi-stretch no-vol; do
    compare+=(--compare "$WORK/ablations/$name")
done
soma eval --model "$reference" "${compare[@]}" "${test_stores[@]}" --no-truth \
    --csv "$WORK/ablations.csv" -o "$WORK/ablations.json" --force >/dev/null
