# The second device call of the headline, on the machine bench/gpu_ft.sh just ran on (while it
# is still warm, so /tmp/ft/ft holds that call's checkpoint): the evals one 570-s call cannot
# hold, in order of worth under DEADLINE. Octo on seeds 0-3 in one command (1024 episodes:
# issue 6's throughput count, one pooled row), Octo zero-shot on seeds 0-2 (the run's exported
# backbone with an untrained head, as in the README pipeline), then the eval ablations (16-sample
# mean, official sampler, temporal ensemble) as far as DEADLINE reaches; then the seed's table
# with gpu_ft.sh's teacher.
# For the recipe's 25K steps, give gpu_ft.sh FT_SECS=370 (octo-small on an H200: ~30 s of compile
# in the first call, then ~79 steps/s; 315 s reached step 22050 on 2026-12-20):
# that call then ends after the teacher's eval, and this one does Octo's.
# Usage on the device:  source bench/device_env.sh && DEADLINE=570 bash bench/gpu_ft_more.sh
set -u
R=${BENCH_TMP:-/tmp}/ft_more PACK=ft_more
FT=${FT:-${BENCH_TMP:-/tmp}/ft/ft}
source bench/gpu_lib.sh
if [ ! -d "$FT/checkpoints" ]; then
  echo "gpu_ft_more: no $FT/checkpoints on this machine: run bench/gpu_ft.sh first (FT=DIR to point elsewhere)"
  exit 1
fi
# ~90 s a seed at N = 256 with this policy (2026-12-20), plus ~60 s of model build and compile
stage eval_octo_1024 420 python3 -m train.eval --policy octo --checkpoint $FT --seeds 0,1,2,3 \
  --num-envs 256 --gl-backend egl --no-progress --video-episodes 4 --out $R/eval_octo_1024 \
  --name "Octo finetuned"
# zero-shot loads an exported model (the run's backbone); without one, a fresh octo_small
ZERO=(); [ -f "$FT/export/config.json" ] && ZERO=(--checkpoint "$FT/export")
# Zero-shot episodes nearly all run to the 200-step cap: 143 s for one seed on an H200 and over
# 150 s on an H100 (2026-12-21). The seed's table wants 3 seeds, so ZERO_SEEDS is 0,1,2 by
# default, the teacher's seeds in gpu_ft.sh (all new episodes since demos have their own reset
# stream), under ZERO_SECS=400: an estimate from the H200's one-seed split (~80 s of start-up,
# ~64 s a seed loop), not yet timed. After the ~163-s 1024-episode stage that leaves a 570-s call
# little or no time for the ablations. ZERO_SEEDS=0 ZERO_SECS=150 is the 2026-12-20 one-seed row.
stage eval_zero ${ZERO_SECS:-400} python3 -m train.eval --policy octo-zero-shot "${ZERO[@]}" \
  --seeds ${ZERO_SEEDS:-0,1,2} \
  --num-envs 256 --gl-backend egl --no-progress --video-episodes 0 --out $R/eval_zero \
  --name "Octo zero-shot (untrained head)"
stage_octo_ablations $FT
done_evals=$(for d in ${BENCH_TMP:-/tmp}/ft/eval_teacher $R/eval_octo_1024 $R/eval_zero $R/eval_octo_k16 \
  $R/eval_octo_ensemble $R/eval_octo_official; do [ -f $d/summary.json ] && echo $d; done)
[ -n "$done_evals" ] && python3 -m train.eval --tables-from $done_evals > $R/table.md 2>&1
pack
echo; echo "[gpu_ft_more] stages:"; cat $R/stages.txt
cat $R/table.md 2>/dev/null || echo "[gpu_ft_more] no eval finished, so no table"
