# One short device call (a lease of ~5-8 min): one figure per issue, cheapest first. Env
# steps/s and SAC time to success (issue 2), the default 300-episode dataset end to end
# (issue 3), octo-base finetune steps/s (issue 5's 25K-step time), EGL renderer frames/s,
# octo-base sampling latency. Stages run in order of worth under DEADLINE (bench/gpu_lib.sh).
# Usage on the device:  source bench/device_env.sh && DEADLINE=280 bash bench/gpu_short.sh
set -u
R=${BENCH_TMP:-/tmp}/short PACK=short
source bench/gpu_lib.sh
TEACHER=mjx_octo/pretrained/teacher_sac
stage_env
stage_sac
stage demos 110 python3 bench/bench_demos.py --teacher $TEACHER --num-envs 300,10000 \
  --e2e-episodes 300 --gl-backend egl --out $R/bench_demos.json
stage_ft_bench 130 octo_base
stage_render
stage_octo_base 100 70
pack
echo; echo "[gpu_short] stages:"; cat $R/stages.txt
for f in env sac demos ft_bench render octo; do echo "--- $f"; tail -n 12 $R/logs/$f.log 2>/dev/null | cut -c1-220; done
