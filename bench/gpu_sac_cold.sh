# Issue 2's cold SAC launch (goal <= 60 s to >= 99% deterministic success, incl. compile), several
# ways side by side on one machine, each on a fresh compile cache. Names pick the way:
#   shipped*    - `python -m train.sac_brax --preset sac_default` as it runs now: brax's evaluator
#                 compiles its unroll once (mjx_octo.compat.evaluator_compiles_once);
#   brax_twice* - that fix off (MJX_OCTO_BRAX_EVAL_ONCE=0): brax's own evaluator, which compiles
#                 the unroll again at the second eval;
#   noautotune* - shipped with XLA_FLAGS=--xla_gpu_autotune_level=0;
#   o0*         - shipped with XLA_FLAGS=--xla_backend_optimization_level=0 (LLVM's cheapest
#                 codegen: training is ~1.5 s of the launch, compiling ~70 s);
#   fast*       - both flags;
#   parallel*   - XLA's compilation parallelism over the host's cores (its LLVM-module twin is
#                 unknown to JAX 0.11.2's XLA; whether this one is, the probe says);
#   noprefill*  - shipped with --min-replay-size 0: brax's prefill program then has no steps, so
#                 XLA drops its loop (on the CPU, 4 envs and 32-unit nets, it compiled in 0.06 s
#                 instead of 17.2 s, beside the training epoch's 25.8 s), and training starts
#                 on an empty replay buffer, which may cost evals: the row says whether it
#                 still reaches >= 0.99 sooner.
# Each flag set is probed first; a set this XLA rejects skips its rows and says so.
# Measured (docs/device_runs/2026-12-22b_h100_sac_cold_demo_mode/call1_gpu_sac_cold, H100, with
# NAMES="shipped_1 brax_twice_1 parallel_1 shipped_2 parallel_2"): shipped 98.1 s and 103.4 s,
# brax_twice's second eval 17-22 s later than shipped's, parallel (then with its LLVM-module
# twin flag) rejected. On a second H100
# (docs/device_runs/2026-12-22c_h100_sac_cold_findings25k): shipped 49.2 s and 49.5 s, noautotune
# 52.0/49.2, o0 56.6, fast 54.6/55.3: the flags do not help, and the host likely sets the compile time.
# Each launch runs to the end of its 300K steps and its final eval: 63-77 s on the fast host,
# ~110-125 s on the slow one (whose launches were cut at 120 s, before their summary lines), so a
# stage may take 150 s and four launches fit a DEADLINE=540 call; the time to success is read
# from the eval lines either way. On the slowest H200s (2026-12-25) a shipped launch needed over
# 150 s: there use SECS=175 with three names.
# Usage on the device:  source bench/device_env.sh && DEADLINE=540 bash bench/gpu_sac_cold.sh
#   (NAMES="..." picks launches and their order, as many as DEADLINE reaches)
# The table is printed last; full logs are in $OUT/sac_cold.tgz.
set -u
: "${OUT:?set OUT, the output dir of the device call}"
R=${BENCH_TMP:-/tmp}/sac_cold PACK=sac_cold
source bench/gpu_lib.sh
NAMES=${NAMES:-"shipped_1 parallel_1 noprefill_1 shipped_2 parallel_2 noprefill_2"}
SECS=${SECS:-150}
flags_for() {  # the XLA_FLAGS a launch name adds
  case "$1" in
    noautotune*) echo "--xla_gpu_autotune_level=0" ;;
    o0*) echo "--xla_backend_optimization_level=0" ;;
    fast*) echo "--xla_gpu_autotune_level=0 --xla_backend_optimization_level=0" ;;
    parallel*) echo "--xla_gpu_force_compilation_parallelism=$(nproc)" ;;
  esac
}
eval_once_for() {  # MJX_OCTO_BRAX_EVAL_ONCE for a launch name: brax_twice* keeps brax's evaluator
  if [[ "$1" == brax_twice* ]]; then echo 0; else echo 1; fi
}
sac_args_for() {  # the train.sac_brax flags a launch name adds
  if [[ "$1" == noprefill* ]]; then echo "--min-replay-size 0"; fi
}
declare -A PROBED PROBE_LOG  # flag set -> 0 (accepted) or 1, and its probe's log: one probe each
known() {  # known FLAGS NAME: does this XLA accept them? (the first launch to ask names the log)
  if [ -z "${PROBED[$1]:-}" ]; then
    PROBE_LOG[$1]="$R/logs/probe_$2.log"
    XLA_FLAGS="${XLA_FLAGS:-} $1" python3 -c \
      "import jax, jax.numpy as jnp; print(jax.jit(lambda x: x * 2)(jnp.ones(3)))" \
      > "${PROBE_LOG[$1]}" 2>&1
    PROBED[$1]=$?
  fi
  return "${PROBED[$1]}"
}
launch() {  # launch NAME: a cold SAC launch, out in R/NAME, its own fresh cache
  local name=$1 add; add=$(flags_for "$name")
  rm -rf "$XLA_CACHE.$name"
  if [ -n "$add" ] && ! known "$add" "$name"; then
    echo "$name skipped: this XLA rejects $add ($(grep -o 'Unknown flag[^.]*' \
      "${PROBE_LOG[$add]}" | head -1))" | tee -a "$R/stages.txt"; return; fi
  local once sac_args words; once=$(eval_once_for "$name"); sac_args=$(sac_args_for "$name")
  read -ra words <<< "${XLA_FLAGS:-} $add"  # XLA reads a blank XLA_FLAGS as a file name: no blanks
  if (( ${#words[@]} )); then
    XLA_FLAGS="${words[*]}" MJX_OCTO_BRAX_EVAL_ONCE=$once SAC_ARGS="$sac_args" \
      stage_sac "$name" "$SECS" "$XLA_CACHE.$name"
  else
    (unset XLA_FLAGS; MJX_OCTO_BRAX_EVAL_ONCE=$once SAC_ARGS="$sac_args" \
      stage_sac "$name" "$SECS" "$XLA_CACHE.$name")
  fi
}
for n in $NAMES; do launch "$n"; done
pack
echo; echo "[gpu_sac_cold] stages:"; cat "$R/stages.txt"
echo; echo "| launch | changes | first eval >= 0.99 | XLA compile | eval unroll compiles |"
echo "|---|---|---|---|---|"
for f in $NAMES; do
  [ -s "$R/logs/$f.log" ] || continue
  # the first eval line at >= 0.99 (the run's own summary line comes after the final eval,
  # which a 120-s stage limit may cut)
  first=$(awk '/\[sac_brax\] step .*eval success/ { for (i = 1; i <= NF; i++) {
      if ($i == "step") s = $(i + 1); if ($i == "t") t = $(i + 1); if ($i == "success") v = $(i + 1) }
      if (v + 0 >= 0.99) { print v " at " s " steps, " t; exit } }' "$R/logs/$f.log")
  comp=$(grep -ho "training's XLA compile [0-9.]* s in [0-9]* programs" "$R/logs/$f.log")
  n=$(python3 -c "import json,sys; d=json.load(open(sys.argv[1])); \
print(d['train_compile'].get('programs_by_function', {}).get('jit(generate_eval_unroll)', '?'))" \
    "$R/$f/train_summary.json" 2>/dev/null)
  read -ra change <<< "$(flags_for "$f") $(sac_args_for "$f")"  # what the launch changes
  [ "$(eval_once_for "$f")" = 0 ] && change+=("MJX_OCTO_BRAX_EVAL_ONCE=0")
  echo "| $f | ${change[*]:-none} | ${first:-none} | ${comp:-?} | ${n:-?} |"
done
