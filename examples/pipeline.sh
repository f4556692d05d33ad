#!/usr/bin/env bash
# The main job: the whole soma pipeline on the built-in synthetic subject, ending in an evaluation table.
#
#   bash examples/pipeline.sh [PRESET [WORK_DIR]]     (default: demo out/demo)
#
# SOMA_SUBJECT=DIR uses an existing subject folder instead of making one with soma synth.
# SOMA_TIMES=DIR writes each command's /usr/bin/time -v report there (DIR/STAGE.time), for the benchmarks.
# The paper preset is made without videos (--no-render): each shot has the detections store of the documented
# detection model instead, so its chain starts at triangulate, which needs the canonical store to tell apart
# the copies of the ids the paper's suit prints more than once.
# The demo preset films all ten exercises in two rounds (20 shots); the main job films two of them, bicep
# curls and squats in both rounds, so that it ends within 20 minutes on 2 cores. SOMA_SHOTS=all (or any
# list soma synth --shots takes) films others.
# synth -> annotate -> bind; per shot: detect | triangulate | filter | residuals; the capture scored
# against the subject's ground truth; train soma and the closed-form linear baseline on the training shots;
# eval on the test shots (LBS, SOMA and the linear baseline, with the truth); export a test motion as an OBJ
# sequence. The last thing printed is the evaluation table.
set -euo pipefail
PRESET="${1:-demo}"
WORK="${2:-out/$PRESET}"
SUBJECT="${SOMA_SUBJECT:-$WORK/subject}"
mkdir -p "$WORK"

# timed STAGE COMMAND...: COMMAND, under /usr/bin/time -v when SOMA_TIMES is set
timed() {
    local stage=$1
    shift
    if [ -n "${SOMA_TIMES:-}" ]; then
        mkdir -p "$SOMA_TIMES"
        /usr/bin/time -v -o "$SOMA_TIMES/$stage.time" "$@"
    else
        "$@"
    fi
}

SHOTS="${SOMA_SHOTS:-}"
if [ -z "$SHOTS" ] && { [ "$PRESET" = demo ] || [ "$PRESET" = paper ]; }; then
    SHOTS=bicep_curls_1,squats_1,bicep_curls_2,squats_2
fi
if [ -z "${SOMA_SUBJECT:-}" ]; then
    shots_option=()
    [ -n "$SHOTS" ] && shots_option=(--shots "$SHOTS")
    # 120 cameras at 5 MP: rendering is out of reach here, and so is a contact sheet of every camera
    render_options=(--preview)
    [ "$PRESET" = paper ] && render_options=(--no-render)
    timed synth soma synth "$SUBJECT" --preset "$PRESET" ${shots_option[@]+"${shots_option[@]}"} \
        "${render_options[@]}" --force >"$WORK/synth.json"
fi
timed annotate soma annotate "$SUBJECT/suit/suit_atlas.png" --mesh "$SUBJECT/suit/skin_bind_uv.obj" \
    --suit "$SUBJECT/suit/suit.json" -o "$WORK/annotation.json" --force >"$WORK/annotate.json"
timed bind soma bind "$SUBJECT" --annotation "$WORK/annotation.json" -o "$WORK/canonical.zarr" --force \
    >"$WORK/bind.json"

shots=$(python -c 'import json, sys; print(" ".join(s["name"] for s in json.load(open(sys.argv[1]))["shots"]))' \
    "$SUBJECT/subject.json")
for shot in $shots; do
    # a --no-render subject has an empty videos/ beside its detections store
    if [ -n "$(ls -A "$SUBJECT/shots/$shot/videos" 2>/dev/null)" ]; then
        timed "$shot.detect" soma detect "$SUBJECT/shots/$shot/videos" --suit "$SUBJECT/suit/suit.json" \
                --threshold-windows 3,13,23 -o "$WORK/$shot.detections.zarr" --force \
            | timed "$shot.triangulate" soma triangulate -o "$WORK/$shot.tracks.zarr" --force \
            | timed "$shot.filter" soma filter -o "$WORK/$shot.filtered.zarr" --force \
            | timed "$shot.residuals" soma residuals --bind "$WORK/canonical.zarr" \
                --motion "$SUBJECT/shots/$shot/motion.bvh" -o "$WORK/$shot.residuals.zarr" --force \
                >"$WORK/$shot.residuals.json"
    elif [ -d "$SUBJECT/shots/$shot/detections.zarr" ]; then
        # score_capture.py reads each shot's detections beside its tracks
        ln -sfn "$(cd "$SUBJECT/shots/$shot" && pwd)/detections.zarr" "$WORK/$shot.detections.zarr"
        timed "$shot.triangulate" soma triangulate "$SUBJECT/shots/$shot/detections.zarr" \
                --canonical "$WORK/canonical.zarr" -o "$WORK/$shot.tracks.zarr" --force \
            | timed "$shot.filter" soma filter -o "$WORK/$shot.filtered.zarr" --force \
            | timed "$shot.residuals" soma residuals --bind "$WORK/canonical.zarr" \
                --motion "$SUBJECT/shots/$shot/motion.bvh" -o "$WORK/$shot.residuals.zarr" --force \
                >"$WORK/$shot.residuals.json"
    else
        echo "pipeline.sh: shot $shot of $SUBJECT has neither videos/ nor detections.zarr; make the subject" \
            "again with soma synth" >&2
        exit 2
    fi
done

timed score_capture python "$(dirname "$0")/score_capture.py" "$SUBJECT" "$WORK"

# the shot lists of each split, one store per line, for train/eval here and for batch_eval.sh / ablations.sh
for split in train test; do
    python - "$SUBJECT/subject.json" "$split" "$WORK" >"$WORK/$split.shots" <<'PY'
import json, sys
for shot in json.load(open(sys.argv[1]))["shots"]:
    if shot["split"] == sys.argv[2]:
        print(f"{sys.argv[3]}/{shot['name']}.residuals.zarr")
PY
done
train_stores=$(cat "$WORK/train.shots")
test_stores=$(cat "$WORK/test.shots")
first_test=$(head -n 1 "$WORK/test.shots")
first_test=$(basename "$first_test" .residuals.zarr)
# soma (the U-Net, trained to convergence) and the closed-form linear baseline, both without the same 10% of
# the markers (soma eval scores those apart: interpolation between markers)
held_out=(--holdout-markers 0.1 --seed 0)
# shellcheck disable=SC2086  # word splitting of the store lists is intended
timed train soma train $train_stores --bind "$WORK/canonical.zarr" "${held_out[@]}" -o "$WORK/soma" --force \
    >"$WORK/train.json"
# shellcheck disable=SC2086
timed train_linear soma train $train_stores --bind "$WORK/canonical.zarr" "${held_out[@]}" --arch linear \
    -o "$WORK/linear" --force >"$WORK/train_linear.json"
mkdir -p "$WORK/export"
timed export soma export --model "$WORK/soma" --motion "$SUBJECT/shots/$first_test/motion.bvh" \
    --format obj --layer skin --colors -o "$WORK/export/$first_test" --force >"$WORK/export.json"
# shellcheck disable=SC2086
timed eval soma eval --model "$WORK/soma" --compare "$WORK/linear" $test_stores \
    --truth "$SUBJECT/truth/truth.zarr" --csv "$WORK/eval.csv" --force >"$WORK/eval.json"
