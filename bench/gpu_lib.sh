# Stage runner shared by the one-call device scripts (bench/gpu_all.sh, bench/gpu_ft.sh).
# Each stage runs under its own time limit, cut to what is left of DEADLINE (seconds since
# T0), so a failure or overrun in one stage still leaves the others' numbers. After every
# stage the run dir R is tarred (without datasets or checkpoints) into $OUT/<name>.tgz.
# Run dirs sit under BENCH_TMP (default /tmp), which tests/test_device_scripts.py points at a
# temp dir to run these scripts on the CPU against a stand-in python3.
T0=$(date +%s)
rm -rf "$R"  # a warm machine may hold an earlier call's run: no stale rows or resumes
mkdir -p "$R/logs"
left() { echo $(( ${DEADLINE:-570} - ($(date +%s) - T0) )); }
pack() {
  tar czf "$OUT/${PACK:-all}.tgz" -C "$R" --exclude=demos --exclude='*.npy' \
    --exclude=checkpoints --exclude=export --exclude=model . 2>/dev/null
}
# Stages that more than one script runs.
stage_env() { stage env 60 python3 bench/bench_env.py --batch-sizes 1024,4096,16384 --steps 200 \
  --out "$R/bench_env.json"; }
stage_render() { stage render 60 python3 bench/bench_render.py --backend egl --workers 1,4,16 \
  --readback sync,pbo --out "$R/bench_render.json"; }
# SAC's persistent compile cache: fresh each call, so its time to success is a cold launch's
# (a warm, reused machine would otherwise keep ~/.cache/mjx_octo/jax); outside R, not packed
XLA_CACHE=${BENCH_TMP:-/tmp}/xla_cache_$PACK
rm -rf "$XLA_CACHE"
stage_sac() {  # stage_sac [NAME [SECONDS [CACHE]]]: the default teacher, out in R/NAME
  local name=${1:-sac} secs=${2:-120} cache=${3:-$XLA_CACHE} more
  read -ra more <<< "${SAC_ARGS:-}"  # SAC_ARGS="--flag value ...": train.sac_brax flags to add
  stage "$name" "$secs" python3 -m train.sac_brax --preset sac_default \
    --compile-cache "$cache" --out "$R/$name" ${more[@]+"${more[@]}"}; }
stage_ft_bench() {  # stage_ft_bench SECONDS PRESETS: finetune steps/s at batch 16
  stage ft_bench "$1" python3 bench/bench_finetune.py --presets "$2" --batch-sizes 16 \
    --steps 200 --steps-per-call 10 --out "$R/bench_ft.json"; }
stage_octo_ablations() {  # stage_octo_ablations CKPT: Octo's eval ablations on seed 0, in order
  # of worth: the 16-sample mean, octo's own sampler, then temporal ensembling (it cut a CPU
  # model's 48/64 to 26/64, docs/RESULTS.md)
  stage eval_k16 180 python3 -m train.eval --policy octo --checkpoint "$1" --seeds 0 \
    --num-envs 256 --gl-backend egl --no-progress --num-samples 16 --video-episodes 0 \
    --out "$R/eval_octo_k16" --name "Octo finetuned (mean of 16 samples)"
  stage eval_official 150 python3 -m train.eval --policy octo --checkpoint "$1" --seeds 0 \
    --num-envs 256 --gl-backend egl --no-progress --sampler official --video-episodes 0 \
    --out "$R/eval_octo_official" --name "Octo finetuned (official sampler)"
  stage eval_ensemble 150 python3 -m train.eval --policy octo --checkpoint "$1" --seeds 0 \
    --num-envs 256 --gl-backend egl --no-progress --ensemble --video-episodes 0 \
    --out "$R/eval_octo_ensemble" --name "Octo finetuned (temporal ensemble)"; }
stage_octo_base() {  # stage_octo_base SECONDS BENCH_BUDGET_S
  stage octo "$1" python3 bench/bench_octo.py --presets octo_base --time-budget-s "$2" \
    --out "$R/bench_octo.json"; }
stage() {  # stage NAME SECONDS CMD...; ONLY=name1,name2 runs just those stages (a short budget)
  local name=$1 secs=$2; shift 2
  local only=${ONLY:-}; only=${only// /}  # "a, b" reads as "a,b"
  if [[ -n "$only" && ",$only," != *",$name,"* ]]; then
    echo "$name skipped (ONLY=$ONLY)" | tee -a "$R/stages.txt"; return; fi
  local l; l=$(left); (( secs > l )) && secs=$l
  if (( secs < 25 )); then echo "$name skipped (time)" | tee -a "$R/stages.txt"; return; fi
  echo "[gpu] === $name (limit ${secs}s) ==="
  local s; s=$(date +%s)
  timeout "$secs" "$@" > "$R/logs/$name.log" 2>&1; local rc=$?
  echo "$name rc=$rc limit=${secs}s took=$(( $(date +%s) - s ))s" | tee -a "$R/stages.txt"
  tail -n 8 "$R/logs/$name.log" | cut -c1-240; pack
}
