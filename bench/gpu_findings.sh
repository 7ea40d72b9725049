# One finding (docs/FINDINGS.md) at its preset's GPU scale, spread over as many device calls as
# it needs: each call runs `python -m train.findings` under DEADLINE and stops it with SIGTERM
# (mid-training octo_ft saves a checkpoint and exits cleanly; a demos or build stage cut short
# runs again, an eval keeps the seeds it finished: train.eval --resume); the next call on the
# still-warm machine runs the same command, which reuses every finished stage and resumes the
# interrupted finetune or eval.
# A two-variant finding at 25K steps each is ~20 min of H200 time, 3 calls; at --ft-steps 12000 it
# took 2 calls (987 s of findings time, 2026-12-22, docs/device_runs/2026-12-22_h200_findings_cameras).
# One variant at 25K with a held-out set (finding_num_demos, H100, 2026-12-22) did its demos, build,
# training and most or all of its eval in a DEADLINE=560 call (535 s of train.findings); a second
# call (DEADLINE=220) then reran the eval (142-155 s), which now keeps the seeds the first finished.
# With 3000 demos (40 s to collect) the first call stopped at step 24,700 of 25K; the second
# (DEADLINE=230) resumed it and ran the eval in 203 s. 40K steps took 542 s, then 331 s.
# One DART variant at 25K (2026-12-23, H100): 548.7 s (training done, eval cut after its first
# seed), then 108.4 s with DEADLINE=230.
# The device run adds only operational settings to the preset (fused steps, plain log lines,
# sparser checkpoints); they do not change training (tests/test_finetune_resume.py), though
# --log-every sets the span each logged loss is the mean of (the table's final train loss).
# DEADLINE counts from this script's start, after device_env.sh and the machine's own start:
# DEADLINE=570 ran 586 s of a 600-s call (2026-12-22), so 540 leaves room for the save and pack.
# Usage on the device:  source bench/device_env.sh && FINDING=finding_cameras DEADLINE=540 \
#   bash bench/gpu_findings.sh      (the same command again for the next call)
# A shorter lease: FINDINGS_ARGS="--ft-steps 12000" (any train.findings flag; the run dir's name
# carries them, and train.findings refuses to reuse stages made with other arguments), or one
# variant: FINDINGS_ARGS="--ft-steps 12000 --only deterministic_demos", then pair it with an
# earlier run on the same seeds and recipe by `python -m train.compare A B` (docs/EVAL.md).
# $OUT/findings_<name>.tgz holds the experiment's small files: tables, logs, metrics, plots, configs.
set -u
FINDING=${FINDING:-finding_cameras}
T0=$(date +%s)
read -ra ARGS <<< "${FINDINGS_ARGS:-}"
TAG=$(echo "${FINDINGS_ARGS:-}" | tr -c 'A-Za-z0-9_.\n-' '_' | sed 's/^[-_]*//')
F=${BENCH_TMP:-/tmp}/findings/$FINDING${TAG:+_$TAG}  # kept on a warm machine between calls, never under R of gpu_lib.sh
mkdir -p "$F"
python3 - "$FINDING" "$F/device_preset.json" <<'EOF'
import json, sys
from mjx_octo.config import find_preset
name, dest = sys.argv[1], sys.argv[2]
preset = json.loads(find_preset(name).read_text())
ft = dict(preset.get("ft", {}))
for key, value in {"steps_per_call": 50, "progress": False, "log_every": 500,
                   "checkpoint_every": 2000}.items():
  ft.setdefault(key, value)
preset["ft"] = ft
preset["_doc"] = f"{name} with device-only operational settings (bench/gpu_findings.sh)"
json.dump(preset, open(dest, "w"), indent=1)
EOF
[ -s "$F/device_preset.json" ] || { echo "[gpu_findings] could not write $F/device_preset.json"; exit 1; }
left=$(( ${DEADLINE:-540} - ($(date +%s) - T0) - 25 ))  # 25 s to save, pack and print
(( left >= 30 )) || { echo "[gpu_findings] DEADLINE=${DEADLINE:-540} leaves ${left}s: too little"; exit 1; }
echo "[gpu_findings] $FINDING: up to ${left}s this call"
s=$(date +%s)
timeout -s TERM -k 20 "$left" python3 -m train.findings --preset "$F/device_preset.json" \
  --out "$F/out" --no-progress "${ARGS[@]}" >> "$F/findings.log" 2>&1
rc=$?
echo "call rc=$rc took=$(( $(date +%s) - s ))s at $(date -u +%FT%TZ)" | tee -a "$F/calls.txt"
# the small files only: the run's model/ dirs hold its params (~0.5 GB a variant), and a pack
# over the carry limit does not come back at all (2026-12-22)
(cd "$F" && find . \( -name '*.json' -o -name '*.jsonl' -o -name '*.md' -o -name '*.csv' \
  -o -name '*.log' -o -name '*.txt' -o -name '*.png' \) -size -8M -not -path '*checkpoint*' \
  -not -path '*/export/*' -not -name episodes.json | tar czf "$OUT/findings_$FINDING${TAG:+_$TAG}.tgz" -T -)
echo; echo "[gpu_findings] calls:"; cat "$F/calls.txt"
grep -h "^\[findings\]\|seed [0-9]:\|step [0-9]*/" "$F/findings.log" | tail -n 40 | cut -c1-220
if [ -f "$F/out/FINDINGS.md" ]; then cat "$F/out/FINDINGS.md"; else
  echo "[gpu_findings] not finished (rc=$rc): run the same command again on this warm machine"; fi
