# One device call that measures every GPU figure we owe, stage by stage, each under its own
# time limit so a failure or overrun in one stage still leaves the others' numbers.
# Usage on the device: source bench/device_env.sh && bash bench/gpu_all.sh
# Writes logs and JSON under $OUT (tarred where a stage makes many files) and prints a table last.
set -u
T0=$(date +%s)
left() { echo $(( ${DEADLINE:-560} - ($(date +%s) - T0) )); }
stage() {  # stage NAME SECONDS CMD...
  local name=$1 secs=$2; shift 2
  local l; l=$(left); (( secs > l )) && secs=$l
  if (( secs < 20 )); then echo "[gpu_all] skip $name (time)"; echo "$name skipped" >> $OUT/stages.txt; return; fi
  echo "[gpu_all] === $name (limit ${secs}s) ==="
  local s=$(date +%s)
  timeout "$secs" "$@" > "$OUT/$name.log" 2>&1; local rc=$?
  echo "$name rc=$rc ${secs}s-limit took=$(( $(date +%s) - s ))s" | tee -a $OUT/stages.txt
  tail -n 12 "$OUT/$name.log"
}
R=/tmp/run; mkdir -p $R
stage env 60 python3 bench/bench_env.py --batch-sizes 1024,4096,16384 --steps 200 --out $OUT/bench_env.json
stage sac 150 python3 -m train.sac_brax --preset sac_default --out $R/sac
tar czf $OUT/teacher.tgz -C $R sac 2>/dev/null
stage demos 110 python3 -m train.collect_demos --preset demos_default --teacher $R/sac --out $R/demos \
  --gl-backend egl --no-progress --contact-sheet $R/contact_sheet.png
cp $R/contact_sheet.png $OUT/ 2>/dev/null
stage octo 150 python3 bench/bench_octo.py --presets octo_base,octo_small --time-budget-s 120 --out $OUT/bench_octo.json
[ -n "${FT_STEPS:-}" ] && stage ft 200 python3 -m train.octo_ft --preset ft_default --dataset $R/demos \
  --model octo_small --num-steps $FT_STEPS --num-envs 256 --out $R/ft
tar czf $OUT/logs.tgz -C $R --exclude='*.npy' --exclude='demos' . 2>/dev/null
echo; echo "[gpu_all] stages:"; cat $OUT/stages.txt
grep -hE "control steps/s|^ +[0-9]+ +200" $OUT/env.log | tail -4
grep -hiE "solved|success" $OUT/sac.log | tail -4
tail -3 $OUT/demos.log
tail -25 $OUT/octo.log
