# One device call for the benchmark figures (issues 2-5): SAC time to success, finetune
# steps/s per model size, Octo latency/throughput/MFU, renderer frames/s. Stage by stage, each
# under its own time limit (bench/gpu_lib.sh); bench/gpu_ft.sh has the headline run.
# Usage on the device:  source bench/device_env.sh && bash bench/gpu_all.sh
# Everything lands in /tmp/run and is tarred (without the image dataset) into $OUT/all.tgz
# after every stage; the stage table and key lines are printed last.
set -u
R=${BENCH_TMP:-/tmp}/run PACK=all
source bench/gpu_lib.sh
stage_sac
# the "about 60K images" scale: this teacher needs ~3 steps an episode, so 10K episodes
stage demos 150 python3 bench/bench_demos.py --teacher mjx_octo/pretrained/teacher_sac \
  --num-envs 300,1000,10000 --e2e-episodes 10000 --gl-backend egl --out $R/bench_demos.json
stage_ft_bench 130 octo_base,octo_small,octo_tiny
stage_octo_base 130 100
stage_render
pack
echo; echo "[gpu_all] stages:"; cat $R/stages.txt
for f in sac ft_bench octo render demos; do echo "--- $f"; tail -n 14 $R/logs/$f.log 2>/dev/null | cut -c1-220; done
