#!/usr/bin/env bash
# Scripted evaluation as a lab runs it: every model folder under MODELS_DIR scored on the shots listed in
# SHOTS_FILE (one residuals store per line), all rows gathered into one CSV.
#
#   bash examples/batch_eval.sh MODELS_DIR SHOTS_FILE OUT.csv
#
# Each model is evaluated by its own `soma eval` run (shots read from stdin), so a broken model fails
# alone: its error is reported and the loop goes on; the exit status is 1 if any model failed.
set -uo pipefail
MODELS="${1:?usage: batch_eval.sh MODELS_DIR SHOTS_FILE OUT.csv}"
SHOTS="${2:?usage: batch_eval.sh MODELS_DIR SHOTS_FILE OUT.csv}"
OUT="${3:?usage: batch_eval.sh MODELS_DIR SHOTS_FILE OUT.csv}"
TMP="$(mktemp -d)"
trap 'rm -rf "$TMP"' EXIT
failed=0
n=0
for model in "$MODELS"/*/; do
    model="${model%/}"
    [ -f "$model/config.json" ] || continue
    name="$(basename "$model")"
    if soma --quiet eval --model "$model" --csv "$TMP/$name.csv" <"$SHOTS" >"$TMP/$name.json"; then
        n=$((n + 1))
    else
        echo "batch_eval: $model failed (see the message above); continuing" >&2
        failed=1
    fi
done
[ "$n" -gt 0 ] || { echo "batch_eval: no model folder (with config.json) evaluated under $MODELS" >&2; exit 1; }
# one header, then every model's rows; the LBS rows of every run are the same numbers, keep the first
python - "$OUT" "$TMP"/*.csv <<'PY'
import csv, sys
out, inputs = sys.argv[1], sys.argv[2:]
rows, header, seen_lbs = [], None, set()
for path in inputs:
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        header = header or reader.fieldnames
        for row in reader:
            key = tuple(row.get(k) for k in ("shot", "method", "muscle") if k in row)
            if row.get("method") == "LBS":
                if key in seen_lbs:
                    continue
                seen_lbs.add(key)
            rows.append(row)
with open(out, "w", newline="") as f:
    writer = csv.DictWriter(f, fieldnames=header)
    writer.writeheader()
    writer.writerows(rows)
print(f"batch_eval: {len(rows)} rows from {len(inputs)} models -> {out}", file=sys.stderr)
PY
exit $failed
