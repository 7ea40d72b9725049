# One device call that measures the GPU figures we owe, stage by stage, each under its own
# time limit, so a failure or overrun in one stage still leaves the others' numbers.
# Usage on the device:  source bench/device_env.sh && bash bench/gpu_all.sh
# Everything lands in /tmp/run and is tarred (without the image dataset) into $OUT/all.tgz
# after every stage; the stage table and key lines are printed last.
set -u
T0=$(date +%s)
R=/tmp/run; mkdir -p $R/logs
left() { echo $(( ${DEADLINE:-570} - ($(date +%s) - T0) )); }
pack() { tar czf $OUT/all.tgz -C $R --exclude=demos --exclude='*.npy' . 2>/dev/null; }
stage() {  # stage NAME SECONDS CMD...
  local name=$1 secs=$2; shift 2
  local l; l=$(left); (( secs > l )) && secs=$l
  if (( secs < 25 )); then echo "$name skipped (time)" | tee -a $R/stages.txt; return; fi
  echo "[gpu_all] === $name (limit ${secs}s) ==="
  local s=$(date +%s)
  timeout "$secs" "$@" > "$R/logs/$name.log" 2>&1; local rc=$?
  echo "$name rc=$rc limit=${secs}s took=$(( $(date +%s) - s ))s" | tee -a $R/stages.txt
  tail -n 8 "$R/logs/$name.log"; pack
}
stage env 60 python3 bench/bench_env.py --batch-sizes 1024,4096,16384 --steps 200 --out $R/bench_env.json
stage sac 120 python3 -m train.sac_brax --preset sac_default --out $R/sac
TEACHER=$R/sac; [ -f $R/sac/teacher/network.json ] || TEACHER=mjx_octo/pretrained/teacher_sac
stage demos 100 python3 -m train.collect_demos --preset demos_default --teacher $TEACHER --out $R/demos \
  --gl-backend egl --no-progress --contact-sheet $R/contact_sheet.png
stage ft_bench 130 python3 bench/bench_finetune.py --presets octo_base,octo_small,octo_tiny --batch-sizes 16 \
  --steps 200 --steps-per-call 10 --out $R/bench_ft.json
stage octo 130 python3 bench/bench_octo.py --presets octo_base --time-budget-s 100 --out $R/bench_octo.json
stage render 45 python3 bench/bench_render.py --backend egl --workers 1,4,16 --out $R/bench_render.json
[ -n "${FT_STEPS:-}" ] && stage ft 300 python3 -m train.octo_ft --preset ft_default --dataset $R/demos \
  --model octo_small --num-steps $FT_STEPS --num-envs 256 --out $R/ft
pack
echo; echo "[gpu_all] stages:"; cat $R/stages.txt
for f in env sac demos ft_bench octo render; do echo "--- $f"; tail -n 14 $R/logs/$f.log 2>/dev/null | cut -c1-220; done
