# Source this at the start of a device command that renders on the CPU with OSMesa (Mesa's
# llvmpipe), e.g. bench/gpu_osmesa.sh; carry [".osmesa"] alone (recipe in docs/BENCHMARKS.md):
# Debian's libosmesa6 and its LLVM, unpacked outside / (packages unpacked into / can break the
# image), plus the few wheels the renderer needs. .whl does not fit beside it in one carry.
mkdir -p /tmp/osmesa
for f in .osmesa/*.deb; do dpkg -x "$f" /tmp/osmesa; done
export LD_LIBRARY_PATH=/tmp/osmesa/usr/lib/x86_64-linux-gnu${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
  --target /tmp/site .osmesa/*.whl || return 1
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa
mkdir -p "$OUT"
# a missing system library (libxml2 is not carried) shows here, not as a renderer error later
ldd /tmp/osmesa/usr/lib/x86_64-linux-gnu/libOSMesa.so.8 \
  /tmp/osmesa/usr/lib/x86_64-linux-gnu/libLLVM-15.so.1 | grep "not found"
python3 -c "import ctypes, mujoco; ctypes.CDLL('libOSMesa.so.8'); print('mujoco', mujoco.__version__, '+ OSMesa', flush=True)"
nproc
