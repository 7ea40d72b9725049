# One short device call (a lease of ~5 min) for the figures that need no training: env
# steps/s, the default 300-episode dataset end to end, EGL renderer frames/s, octo-base
# sampling latency. Stages run in order of worth under DEADLINE (bench/gpu_lib.sh).
# Usage on the device:  source bench/device_env.sh && DEADLINE=280 bash bench/gpu_short.sh
set -u
R=/tmp/short PACK=short
source bench/gpu_lib.sh
TEACHER=mjx_octo/pretrained/teacher_sac
stage_env
stage demos 110 python3 bench/bench_demos.py --teacher $TEACHER --num-envs 300,10000 \
  --e2e-episodes 300 --gl-backend egl --out $R/bench_demos.json
stage_render
stage_octo_base 100 70
pack
echo; echo "[gpu_short] stages:"; cat $R/stages.txt
for f in env demos render octo; do echo "--- $f"; tail -n 12 $R/logs/$f.log 2>/dev/null | cut -c1-220; done
