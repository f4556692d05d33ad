#!/usr/bin/env bash
# The main job: the whole soma pipeline on the built-in synthetic subject, ending in an evaluation table.
#
#   bash examples/pipeline.sh [PRESET [WORK_DIR]]     (default: demo out/demo)
#
# SOMA_SUBJECT=DIR uses an existing subject folder instead of making one with soma synth.
# synth -> annotate -> bind; then per shot: detect | triangulate | filter | residuals; then the scores
# of the reconstructed tracks and residuals against the subject's ground truth.
set -euo pipefail
PRESET="${1:-demo}"
WORK="${2:-out/$PRESET}"
SUBJECT="${SOMA_SUBJECT:-$WORK/subject}"
mkdir -p "$WORK"

if [ -z "${SOMA_SUBJECT:-}" ]; then
    soma synth "$SUBJECT" --preset "$PRESET" --preview --force >"$WORK/synth.json"
fi
soma annotate "$SUBJECT/suit/suit_atlas.png" --mesh "$SUBJECT/suit/skin_bind_uv.obj" --suit "$SUBJECT/suit/suit.json" \
    -o "$WORK/annotation.json" --force >"$WORK/annotate.json"
soma bind "$SUBJECT" --annotation "$WORK/annotation.json" -o "$WORK/canonical.zarr" --force >"$WORK/bind.json"

shots=$(python -c 'import json, sys; print(" ".join(s["name"] for s in json.load(open(sys.argv[1]))["shots"]))' \
    "$SUBJECT/subject.json")
for shot in $shots; do
    soma detect "$SUBJECT/shots/$shot/videos" --suit "$SUBJECT/suit/suit.json" --threshold-windows 3,13,23 \
            -o "$WORK/$shot.detections.zarr" --force \
        | soma triangulate -o "$WORK/$shot.tracks.zarr" --force \
        | soma filter -o "$WORK/$shot.filtered.zarr" --force \
        | soma residuals --bind "$WORK/canonical.zarr" --motion "$SUBJECT/shots/$shot/motion.bvh" --bvh-units m \
            -o "$WORK/$shot.residuals.zarr" --force >"$WORK/$shot.residuals.json"
done

python "$(dirname "$0")/score_capture.py" "$SUBJECT" "$WORK"
