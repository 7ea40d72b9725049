# One device call for the figures the first short call (2026-12-20, gpu_short.sh) left owed:
# the default 300-episode dataset end to end with bench_demos' memory fix, and the ~60K-image
# 10K-episode one (issue 3); the octo-base train step at batch 256 and its MFU (issue 4); the
# SAC teacher's launch-to-success split into XLA compile per phase, cold and with a warm
# persistent cache, and with GPU autotuning off (issue 2); octo-small/tiny finetune steps/s
# (issue 5); and, from a profile of bench_octo's train steps (batch 256 and 16), whether
# they are launch-bound or compute-bound. Stages run in order of worth under DEADLINE (bench/gpu_lib.sh).
# Usage on the device:  source bench/device_env.sh && DEADLINE=570 bash bench/gpu_rest.sh
set -u
R=/tmp/rest PACK=rest
source bench/gpu_lib.sh
TEACHER=mjx_octo/pretrained/teacher_sac
stage_sac  # cold: its cache ($XLA_CACHE, bench/gpu_lib.sh) starts empty each call
stage demos 90 python3 bench/bench_demos.py --teacher $TEACHER --num-envs 300 \
  --e2e-episodes 300 --gl-backend egl --out $R/bench_demos.json
# profiles (large) stay outside R; their busy fraction and top kernels land in the JSON
stage octo_b256 130 python3 bench/bench_octo.py --presets octo_base --train-batches 256,16 \
  --time-budget-s 100 --profile-dir /tmp/octo_profile --out $R/bench_octo_b256.json
stage_sac sac_warm 80  # the second launch: the programs the first one wrote
rm -rf "$XLA_CACHE.noautotune"  # cold again, like the first launch, but without autotuning
XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_autotune_level=0" stage_sac sac_noautotune 90 \
  "$XLA_CACHE.noautotune"
stage demos_10k 150 python3 bench/bench_demos.py --teacher $TEACHER --num-envs 10000 \
  --e2e-episodes 10000 --gl-backend egl --out $R/bench_demos_10k.json
stage_ft_bench 130 octo_small,octo_tiny
pack
echo; echo "[gpu_rest] stages:"; cat $R/stages.txt
for f in sac sac_warm sac_noautotune; do echo "--- $f"; grep -h "first eval\|XLA compile" \
  $R/logs/$f.log 2>/dev/null | cut -c1-300; done
for f in demos octo_b256 demos_10k ft_bench; do echo "--- $f"; tail -n 12 $R/logs/$f.log \
  2>/dev/null | cut -c1-220; done
