# The second device call of the headline, on the machine bench/gpu_ft.sh just ran on (while it
# is still warm, so /tmp/ft/ft holds that call's checkpoint): the evals one 570-s call cannot
# hold. Octo on seeds 1-3 (with seed 0, 1024 episodes: issue 6's throughput count), Octo
# zero-shot (the run's exported backbone, untrained head) on seeds 0-2, the official-sampler ablation and
# the 16-sample mean, then the seed's table over every row it has (gpu_ft.sh's too).
# Usage on the device:  source bench/device_env.sh && DEADLINE=570 bash bench/gpu_ft_more.sh
set -u
R=/tmp/ft_more PACK=ft_more
FT=${FT:-/tmp/ft/ft}
source bench/gpu_lib.sh
if [ ! -d "$FT/checkpoints" ]; then
  echo "gpu_ft_more: no $FT/checkpoints on this machine: run bench/gpu_ft.sh first (FT=DIR to point elsewhere)"
  exit 1
fi
stage eval_octo_more 330 python3 -m train.eval --policy octo --checkpoint $FT --seeds 1,2,3 \
  --num-envs 256 --gl-backend egl --no-progress --video-episodes 0 --out $R/eval_octo_more \
  --name "Octo finetuned"
# zero-shot loads an exported model (the run's backbone); without one, a fresh octo_small
ZERO=(); [ -f "$FT/export/config.json" ] && ZERO=(--checkpoint "$FT/export")
stage eval_zero 200 python3 -m train.eval --policy octo-zero-shot "${ZERO[@]}" --seeds 0,1,2 \
  --num-envs 256 --gl-backend egl --no-progress --video-episodes 0 --out $R/eval_zero \
  --name "Octo zero-shot"
stage eval_official 150 python3 -m train.eval --policy octo --checkpoint $FT --seeds 0 \
  --num-envs 256 --gl-backend egl --no-progress --sampler official --video-episodes 0 \
  --out $R/eval_octo_official --name "Octo finetuned (official sampler)"
stage eval_k16 180 python3 -m train.eval --policy octo --checkpoint $FT --seeds 0 \
  --num-envs 256 --gl-backend egl --no-progress --num-samples 16 --video-episodes 0 \
  --out $R/eval_octo_k16 --name "Octo finetuned (mean of 16 samples)"
done_evals=$(for d in /tmp/ft/eval_teacher /tmp/ft/eval_octo $R/eval_octo_more $R/eval_zero \
  $R/eval_octo_official $R/eval_octo_k16; do [ -f $d/summary.json ] && echo $d; done)
[ -n "$done_evals" ] && python3 -m train.eval --tables-from $done_evals > $R/table.md 2>&1
pack
echo; echo "[gpu_ft_more] stages:"; cat $R/stages.txt
cat $R/table.md 2>/dev/null
