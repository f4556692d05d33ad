#!/usr/bin/env bash
# The paper's Tables 2 and 3 on a pipeline.sh work folder: the three architectures (linear, MLP, U-Net)
# and the four loss ablations, trained on the training shots and scored on the test shots in one table.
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

train() {  # name, then soma train options
    local name="$1"; shift
    soma --quiet train "${train_stores[@]}" --bind "$WORK/canonical.zarr" ${length[@]+"${length[@]}"} "$@" \
        -o "$WORK/ablations/$name" --force >"$WORK/ablations/$name.json"
}
reference="$WORK/soma"
if [ ! -f "$reference/config.json" ] || [ -n "$EPOCHS" ]; then
    train unet --arch unet
    reference="$WORK/ablations/unet"
fi
train linear --arch linear      # Table 2
train mlp --arch mlp
train no-physics --ablate physics     # Table 3
train no-vector --ablate vector
train no-bi-stretch --ablate bi-stretch
train no-vol --ablate vol

compare=()
for name in linear mlp no-physics no-vector no-bi-stretch no-vol; do
    compare+=(--compare "$WORK/ablations/$name")
done
soma eval --model "$reference" "${compare[@]}" "${test_stores[@]}" --no-truth \
    --csv "$WORK/ablations.csv" -o "$WORK/ablations.json" --force >/dev/null
