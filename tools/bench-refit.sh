#!/usr/bin/env bash
# The journal refit (`pickcell calibrate --from-journal`) measured: a cell calibrated on the
# structured-light model (the shipped calibrations) runs on the active-stereo camera; it keeps
# the frames of its singulated picks and confirmed operator poses while delivering orders on
# collection seeds; the gate is judged on held-out bins (other seeds, stereo camera) before and
# after the refit, beside a synthetic calibration made for the stereo camera.
#
#   tools/bench-refit.sh [OUT] [ORDERS]      (release build of pickcell first)
#
# Collection seeds: 200001.. (one order of one part of each type per seed); report seeds:
# 300000..300011 (scene exports). Nothing is tuned on either.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=$(realpath -m "${1:-/tmp/pickcell-refit-bench}")
ORDERS=${2:-6}
PC=target/release/pickcell
[ -x "$PC" ] || { echo "build first: cargo build --release -p pickcell" >&2; exit 1; }
rm -rf "$OUT"
mkdir -p "$OUT/cal" "$OUT/eval" "$OUT/stereo-cal"
cp config/calibration/*.toml "$OUT/cal/"
# Every config below derives from this copy: an edit of config/cell.toml while the bench runs
# (it takes a quarter of an hour) must not change it halfway.
cp config/cell.toml "$OUT/cell.toml"
CFG=config/zz-refit-bench.toml
trap 'rm -f "$CFG"' EXIT
make_cfg() { # seed calibration-dir
    sed -e 's/noise-model = "structured-light"/noise-model = "active-stereo"/' \
        -e "s|^calibration-dir = \"calibration\"|calibration-dir = \"$2\"|" \
        -e "s|^state-dir = \"../state\"|state-dir = \"$OUT/state\"|" \
        -e "s/^seed = 7$/seed = $1/" \
        -e 's/{ part = "shaft", count = 2, accuracy-mm = 2.0 },/{ part = "shaft", count = 1, accuracy-mm = 2.0 }, { part = "calibration-block", count = 1, accuracy-mm = 2.0 }, { part = "hex-prism", count = 1, accuracy-mm = 2.0 }, { part = "u-channel", count = 1, accuracy-mm = 2.0 },/' \
        "$OUT/cell.toml" >"$CFG"
}
echo "== collecting: $ORDERS orders on the stereo camera, shipped (structured-light) calibrations"
for k in $(seq 1 "$ORDERS"); do
    seed=$((200000 + k))
    make_cfg "$seed" "$OUT/cal"
    $PC run --config "$CFG" --cell "refit$k" --exit-when-idle 2>/dev/null | grep -E "parts delivered|interventions|randomize-bin" | sed "s/^/  seed $seed: /" || true
    mkdir -p "$OUT/state/refit-examples"
    if [ -d "$OUT/state/refit$k-examples" ]; then
        for f in "$OUT/state/refit$k-examples"/cycle-*; do
            [ -d "$f" ] && mv "$f" "$OUT/state/refit-examples/$(basename "$f")-s$k" || true
        done
    fi
done
# kept_frames reads cycle-N names: renumber so they stay unique.
i=0
for f in "$OUT/state/refit-examples"/cycle-*-s*; do
    [ -d "$f" ] || continue
    i=$((i + 1))
    mv "$f" "$OUT/state/refit-examples/cycle-$i"
done
echo "  kept frames: $i ($(du -sh "$OUT/state/refit-examples" | cut -f1))"
grep -h '^source' "$OUT/state/refit-examples"/cycle-*/truth.toml | sed 's/ [a-z-]*: the pose.*//' | sort | uniq -c | sed 's/^/  /'
echo "== held-out bins: seeds 300000..300011, stereo camera"
make_cfg 7 "$OUT/cal"
for s in $(seq 300000 300011); do
    $PC scene export --config "$CFG" --seed "$s" --out "$OUT/eval/s$s" >/dev/null
done
echo "== before: shipped structured-light calibrations"
$PC evaluate gate --config "$CFG" --dataset "$OUT/eval" 2>/dev/null | tail -n +1 | grep -v '^{' | head -20
echo "== refit from the journal (cold start of this camera + kept frames)"
$PC calibrate --config "$CFG" --all --samples 60 --from-journal --cell refit 2>/dev/null | cut -c1-160
echo "== after the refit"
$PC evaluate gate --config "$CFG" --dataset "$OUT/eval" 2>/dev/null | grep -v '^{' | head -20
echo "== refit on a structured-light cold start (the simulator's model is not the camera)"
mkdir -p "$OUT/cal-slbase"
cp config/calibration/*.toml "$OUT/cal-slbase/"
make_cfg 7 "$OUT/cal-slbase"
sed -i 's/noise-model = "active-stereo"/noise-model = "structured-light"/' "$CFG"
$PC calibrate --config "$CFG" --all --samples 60 --from-journal --cell refit >/dev/null 2>&1
make_cfg 7 "$OUT/cal-slbase"
$PC evaluate gate --config "$CFG" --dataset "$OUT/eval" 2>/dev/null | grep -v '^{' | head -20
echo "== beside: synthetic calibration made for the stereo camera (no kept frames)"
make_cfg 7 "$OUT/stereo-cal"
$PC calibrate --config "$CFG" --all --samples 60 >/dev/null 2>&1
$PC evaluate gate --config "$CFG" --dataset "$OUT/eval" 2>/dev/null | grep -v '^{' | head -20
