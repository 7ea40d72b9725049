# One device call for issue 3's last figure: the renderer's frames/s per worker and in total
# with OSMesa (CPU, llvmpipe) on the device host's 16 cores, shadows off as the datasets render
# them, and one shadowed row for the look/speed trade. Each stage under DEADLINE (bench/gpu_lib.sh).
# Usage on the device (carry [".osmesa"]):
#   source bench/osmesa_env.sh && DEADLINE=300 bash bench/gpu_osmesa.sh
set -u
R=${BENCH_TMP:-/tmp}/osmesa_run PACK=osmesa
source bench/gpu_lib.sh
stage render_osmesa 180 python3 bench/bench_render.py --backend osmesa --workers 1,4,8,16 \
  --frames-per-worker 60 --out "$R/bench_render_osmesa.json"
stage render_osmesa_shadows 90 python3 bench/bench_render.py --backend osmesa --workers 1,16 \
  --frames-per-worker 10 --shadows on --repeats 1 --out "$R/bench_render_osmesa_shadows.json"
pack
echo; echo "[gpu_osmesa] stages:"; cat $R/stages.txt
for f in render_osmesa render_osmesa_shadows; do echo "--- $f"; tail -n 8 $R/logs/$f.log \
  2>/dev/null | cut -c1-220; done
