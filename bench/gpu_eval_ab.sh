# The closed-loop eval under one environment variable's ways, side by side on one checkpoint: a
# fresh train.eval process per way, in turn (ROUNDS rounds, the even ones in reverse order), each
# on the same SEEDS, so every seed loop after a process's first (which compiles) is a steady state
# to set against the other way's. By default MJX_OCTO_SAMPLE_GEMM's "default" (XLA's own options)
# against "cublaslt" (the GPU's default since 2026-12-24, from 11.7% more b256 samples/s in
# bench_octo.py on an H200; docs/BENCHMARKS.md, the MFU row), the eval's own gain being owed.
# On an H100 (2026-12-24, one process a way, seed 0 only, by hand): seed 0's loop took 49.5 s
# with cublaslt and 55.1 s with default, compiles included; other runs' later loops took 25-28 s
# under either, so only a side-by-side steady state can tell them apart.
# CKPT: an Octo run dir or export on the warm machine, such as the one a gpu_findings.sh call
# left (/tmp/findings/<finding>_<args>/out/<variant>/ft). A process of SEEDS=0,1 at N = 256 should
# take ~110 s on an H100 (an estimate: ~28 s to start, ~50 s seed 0, ~27 s seed 1, from the runs
# above and the findings evals).
# GL=osmesa runs it on a CPU host (the device image renders with EGL only).
# Usage on the device:  source bench/device_env.sh && CKPT=/tmp/findings/.../ft DEADLINE=480 \
#   bash bench/gpu_eval_ab.sh       (AB_VAR, AB_WAYS, ROUNDS, SEEDS, NUM_ENVS, GL, MAX_STEPS)
# $OUT/eval_ab.tgz holds each process's log, summary.json and episodes.csv; the table comes last.
set -u
T0=$(date +%s)
CKPT=${CKPT:-}
if [[ -z "$CKPT" || ! -e "$CKPT" ]]; then
  echo "[gpu_eval_ab] CKPT=${CKPT:-(unset)} is no checkpoint here: set CKPT to an Octo run dir or export"
  exit 2
fi
VAR=${AB_VAR:-MJX_OCTO_SAMPLE_GEMM}
read -ra WAYS <<< "${AB_WAYS:-default cublaslt}"
R=${BENCH_TMP:-/tmp}/eval_ab
rm -rf "$R" && mkdir -p "$R" "${OUT:?set OUT to the folder that comes back}"
for i in $(seq "${ROUNDS:-1}"); do
  order=("${WAYS[@]}")
  (( i % 2 == 0 )) && mapfile -t order < <(printf '%s\n' "${WAYS[@]}" | tac)
  for g in "${order[@]}"; do
    left=$(( ${DEADLINE:-480} - ($(date +%s) - T0) - 25 ))  # 10 s to kill, 15 to pack and print
    if (( left < 60 )); then echo "[gpu_eval_ab] $g round $i skipped: ${left}s left" | tee -a "$R/runs.txt"; continue; fi
    s=$(date +%s)
    env "$VAR=$g" timeout -k 10 "$left" python3 -m train.eval --policy octo --checkpoint "$CKPT" \
      --seeds "${SEEDS:-0,1}" --num-envs "${NUM_ENVS:-256}" --gl-backend "${GL:-egl}" \
      --no-progress --video-episodes 0 ${MAX_STEPS:+--max-steps "$MAX_STEPS"} \
      --out "$R/${g}_$i" > "$R/${g}_$i.log" 2>&1
    echo "[gpu_eval_ab] $VAR=$g round $i rc=$? took=$(( $(date +%s) - s ))s" | tee -a "$R/runs.txt"
  done
done
(cd "$R" && find . \( -name summary.json -o -name episodes.csv -o -name '*.log' -o -name runs.txt \) \
  | tar czf "$OUT/eval_ab.tgz" -T -)
echo; echo "[gpu_eval_ab] $CKPT, seeds ${SEEDS:-0,1} x ${NUM_ENVS:-256} envs"
python3 - "$R" "$VAR" <<'EOF'
import json, re, sys
from pathlib import Path
from mjx_octo.evaluation.tables import markdown_table, per_seed_table
runs, var = Path(sys.argv[1]), sys.argv[2]
last = []  # one row a process: the short table, printed last
for line in (runs / "runs.txt").read_text().splitlines():
  skipped = re.search(r"\] (\S+) round (\d+) skipped", line)
  if skipped:
    last.append([skipped[1], skipped[2], "skipped: too little DEADLINE left", "—"])
    continue
  m = re.search(r"=(\S+) round (\d+) rc=(\d+)", line)
  if not m:
    continue
  way, rnd, rc = m.groups()
  summary = runs / f"{way}_{rnd}" / "summary.json"
  seeds = json.loads(summary.read_text()).get("per_seed", []) if summary.exists() else []
  if not seeds:
    last.append([way, rnd, f"no summary (rc={rc})", "—"])
    continue
  print(per_seed_table(f"{var}={way} round {rnd}", seeds), end="\n\n")
  later = [s["wall_s"] for s in seeds[1:]]
  last.append([way, rnd, f"{sum(s['successes'] for s in seeds)}/{sum(s['episodes'] for s in seeds)}",
               f"{sum(later) / len(later):.1f}" if later else "—"])
print(markdown_table((var, "round", "successes", "steady-state loop s (seeds after the first)"), last))
EOF
