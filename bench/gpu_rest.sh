# One device call for the figures the short call (2026-12-20, gpu_short.sh) left owed:
# the default 300-episode dataset end to end with bench_demos' memory fix, and the ~60K-image
# 10K-episode one (issue 3); the octo-base train step at batch 256 and its MFU (issue 4); the
# SAC teacher's launch-to-success split into XLA compile per phase, cold and with a warm
# persistent cache, and with GPU autotuning off (issue 2); finetune steps/s, now octo-base's
# alone (issue 5: octo-small and octo-tiny were measured on an H200, 2026-12-21 and -22); and, from a profile of bench_octo's train steps (batch 256 and 16), whether
# they are launch-bound or compute-bound. Stages run in order of worth under DEADLINE (bench/gpu_lib.sh).
# Its first run (2026-12-20 05:01, DEADLINE=450, docs/device_runs/2026-12-20_h200_gpu_rest) got
# all but the 10K-episode dataset's end-to-end time, the finetune steps/s and the batch-16 train
# step; its second (2026-12-21 18:34 on an H100, DEADLINE=555,
# docs/device_runs/2026-12-21_h100_dart1/call3_gpu_rest) got the 10K-episode dataset, the
# read-backs and SAC, but its finetune steps/s (130 s, nothing printed after octo-small started)
# and batch-16 step (100 s, out after its profile) ran out of time. So the finetune steps/s run
# first, with more time, then both train steps (256 and 16) in one stage; the stages it
# measured follow as repeats. octo_attn asks which attention gives
# the b256 step the most MFU (H100, 2026-12-22: cuDNN without remat, 31.4%).
# Usage on the device:  source bench/device_env.sh && DEADLINE=570 bash bench/gpu_rest.sh
# A short lease, one stage only:  ... && ONLY=ft_bench DEADLINE=260 bash bench/gpu_rest.sh
set -u
R=${BENCH_TMP:-/tmp}/rest PACK=rest
source bench/gpu_lib.sh
TEACHER=mjx_octo/pretrained/teacher_sac
# the model build with JAX's threefry GPU kernel against the default lowering, fresh processes,
# and whether both give bit-identical params (new on 2026-12-22, unmeasured on a GPU)
stage init 240 python3 bench/bench_init.py --presets octo_tiny --out $R/bench_init.json
# octo-base's 25K-step time (issue 5 names an H100; its only row is an H200's, 2026-12-20); octo-small
# (2026-12-21) and octo-tiny (2026-12-22) were measured on an H200
stage_ft_bench 240 octo_base
# profiles (large) stay outside R; their busy fraction and top kernels land in the JSON
# both train steps, batch 256 (issue 4's MFU) then 16, each with its profile
stage octo_b256 220 python3 bench/bench_octo.py --presets octo_base --train-batches 256,16 \
  --time-budget-s 190 --profile-dir "${BENCH_TMP:-/tmp}/octo_profile" --out $R/bench_octo_b256.json
# issue 4's question at batch 256 alone: which attention gives octo-base's train step the most
# MFU (cuDNN flash attention's backward took ~20% of the cudnn step for ~12% of its FLOPs).
# cuDNN first, as the same card's baseline; XLA's and einsum attention hold the N^2 scores, so
# they run with remat, and XLA's without it (the likeliest OOM) last. A b256 row took ~53 s
# (42 s of it compiling, H200); the JSON is rewritten after each row. Alone:
#   ONLY=octo_attn DEADLINE=360 bash bench/gpu_rest.sh
stage octo_attn 330 python3 bench/bench_octo.py --presets octo_base --time-budget-s 260 \
  --rows train:256:bf16:cudnn,train:256:bf16:cudnn:remat,train:256:bf16:xla:remat,\
train:256:bf16:einsum:remat,train:256:bf16:xla --out "$R/bench_octo_attn.json"
# issue 4's what-is-left: which lines of the model the b256 step's memory-bound kernels (transposes,
# reductions, convert-multiply: ~29% of the H100's step, 2026-12-23) come from. One cuDNN row with
# XLA's optimised HLO dumped and a profile, then bench/hlo_fusions.py joins the two by fusion name.
# Alone:  ONLY=octo_hlo,hlo_join DEADLINE=300 bash bench/gpu_rest.sh
HLO_DUMP=${BENCH_TMP:-/tmp}/octo_hlo_dump HLO_PROF=${BENCH_TMP:-/tmp}/octo_hlo_profile
rm -rf "$HLO_DUMP" "$HLO_PROF"
stage octo_hlo 200 env XLA_FLAGS="${XLA_FLAGS:-} --xla_dump_to=$HLO_DUMP --xla_dump_hlo_as_text \
--xla_dump_hlo_module_re=jit_step" python3 bench/bench_octo.py --presets octo_base \
  --rows train:256:bf16:cudnn --profile-dir "$HLO_PROF" --profile-steps 3 \
  --out "$R/bench_octo_hlo.json"
stage hlo_join 60 python3 bench/hlo_fusions.py "$HLO_DUMP" "$HLO_PROF" --steps 3 --top 40 \
  --out "$R/hlo_fusions.json"
# the HLO and the trace themselves, so hlo_fusions.py can run here later if hlo_join had no time;
# in their own $OUT/octo_hlo.tgz, so they cannot push the run's pack past what comes back
K=${BENCH_TMP:-/tmp}/octo_hlo_keep
rm -rf "$K" && mkdir -p "$K"
for f in "$HLO_DUMP"/*jit_step*after_optimizations.txt; do
  [ -f "$f" ] && gzip -c "$f" > "$K/$(basename "$f").gz"; done
find "$HLO_PROF" -name perfetto_trace.json.gz -exec cp {} "$K/" \; 2>/dev/null
[ -n "$(ls -A "$K")" ] && tar czf "$OUT/octo_hlo.tgz" -C "$K" .
# pre-LN sub-blocks at the step's shapes with the norms' and biases' gradients as JAX's own, as
# hand-written f32 sums and as dots with ones (param_grads.sum_rows), and a positional embedding's
# batch sum both ways: time, transposing fusions and matmuls each (30 s on an H200, 2026-12-24).
# Neither card's run made the model's batch-minor transposes here, so it times the sums only.
# Alone:  ONLY=norm_grads DEADLINE=150 bash bench/gpu_rest.sh
stage norm_grads 120 python3 bench/bench_norm_grads.py --out "$R/bench_norm_grads.json"
# issue 4's next lead (2026-12-24): under pos_dot every cuBLASLt matmul of the b256 step ran with
# epilogue DEFAULT, and the MLP's GELU line cost 23 ms. Two of the model's MlpBlocks at the step's
# shapes, trained, trained without biases and forward only: which epilogues XLA gives their GEMMs
# (bench/bench_mlp_epilogue.py). On an H200 (2026-12-24) all three ways stayed DEFAULT, the forward
# pass included, and the run took 150 s, 115 of them compiling (61 s train, 52 s train_no_bias).
# XLA's source (read, not run) says the cuBLAS rewriter folds epilogues only into cuBLASLt calls
# (xla_gpu_enable_cublaslt, off by default) and that its Triton GEMM rewriter claims the dots
# first, so now the ways compile under XLA's defaults, with Triton GEMMs off and cuBLASLt on
# (cublas), and with no cuBLAS fallback (triton_only), plus the forward pass with its bias and
# GELU in f32 (forward_f32): which of them gets a BIAS or GELU epilogue. One process per option
# set (MLP_SETS, space-separated), since XLA's in-process autotuning cache ignores the options.
# On an H100 (2026-12-24, docs/device_runs/2026-12-24e_h100_dart_octo_recipe_epilogues) cublas
# gave the forward BIAS and BIAS_GELU epilogues (7.48 -> 5.70 ms) but training only BIAS ones
# (19.57 -> 20.39 ms); triton_only was slower in all three ways. A set took ~49 s there.
# Alone:  ONLY=mlp_epilogue DEADLINE=300 bash bench/gpu_rest.sh
stage mlp_epilogue 270 bash -c 'rc=0; for o in $1; do echo "[mlp_epilogue] $o"
  python3 bench/bench_mlp_epilogue.py --ways train,forward,forward_f32 --option-sets "$o" \
    --out "$0/bench_mlp_epilogue_$o.json" || { rc=$?; echo "[mlp_epilogue] $o failed (rc=$rc)"; }
  done; exit $rc' "$R" "${MLP_SETS:-default cublas triton_only}"
# the whole b256 step under XLA flag sets, fresh processes in turn (XLA_AB: sets separated by ';',
# "none" for XLA's defaults, blanks around a set ignored; XLA_AB_ROUNDS=1 round),
# each JSON naming its meta.xla_flags and its train row's gemm_calls and cublas_epilogues: whether
# the model's GEMMs take the epilogues too, and the step with them. On an H100 (2026-12-23) Triton
# GEMMs off alone and cuBLASLt on alone each left the step within 1%, with no census then; both
# together gave 309.2 ms against the default's 308.2 in param_grads_ab's run (H100, 2026-12-24,
# where the "none" set was lost to a blank XLA_FLAGS, since fixed). A set's fresh process took 84 s
# with its 57.9-s compile on an H200 (2026-12-25), so 75 s a set cut the second: 110 s a set.
# Alone:  ONLY=xla_flags_ab DEADLINE=260 bash bench/gpu_rest.sh
XLA_AB=${XLA_AB:-none;--xla_gpu_enable_triton_gemm=false --xla_gpu_enable_cublaslt=true}
IFS=';' read -ra xla_sets <<< "$XLA_AB"
stage xla_flags_ab $(( 110 * ${#xla_sets[@]} * ${XLA_AB_ROUNDS:-1} )) bash -c \
  'rc=0; IFS=";" read -ra sets <<< "$2"; for i in $(seq "$1"); do for j in "${!sets[@]}"; do
  read -r f <<< "${sets[$j]}"; [[ -z $f ]] && { echo "[xla_flags_ab] set $j is blank"; rc=2
  continue; }; [[ $f == none ]] && f=""; echo "[xla_flags_ab] set $j round $i: ${f:-none}"
  # every line of the flags; XLA reads a blank XLA_FLAGS as a file name: unset, never blank
  read -rd "" -a w <<< "${XLA_FLAGS:-} $f" || :
  env -u XLA_FLAGS ${w[0]:+"XLA_FLAGS=${w[*]}"} python3 bench/bench_octo.py --presets octo_base \
    --rows train:256:bf16:cudnn --out "$0/bench_octo_b256_xla_set${j}_$i.json" \
    || { rc=$?; echo "[xla_flags_ab] set $j round $i failed (rc=$rc)"; }; done; done; exit $rc' \
  "$R" "${XLA_AB_ROUNDS:-1}" "$XLA_AB"
# stage_env_ab NAME VAR WAYS ROUNDS SECS ROWS STEM REVERSE: octo-base's ROWS in a fresh
# bench_octo.py process per way of WAYS (space-separated) under VAR=way, ROUNDS rounds (the even
# ones in reverse order where REVERSE is 1), SECS a process; a failed process is logged and the
# rest still run. JSONs: $R/STEM_<way>_<round>.json.
stage_env_ab() {
  local ways; read -ra ways <<< "$3"
  stage "$1" $(( $5 * ${#ways[@]} * $4 )) bash -c 'rc=0
    for i in $(seq "$4"); do order=$3
      (( $8 && i % 2 == 0 )) && order=$(printf "%s\n" $3 | tac | xargs)
      for g in $order; do echo "[$1] $g $i"
        env "$2=$g" python3 bench/bench_octo.py --presets octo_base --rows "$6" \
          --out "$0/$7_${g}_$i.json" || { rc=$?; echo "[$1] $g $i failed (rc=$rc)"; }
      done; done; exit $rc' "$R" "$@"
}
# the b256 step with the positional embeddings' gradients as dots with ones (pos_dot, the default
# since 2026-12-24: 286-287 against autodiff's 313-315 ms on an H200) and as JAX's own (autodiff),
# in fresh processes in turn (AB_WAYS, space-separated; AB_ROUNDS=2 rounds; a row ~58 s, 32-42 of
# it compiling, on an H200), each JSON's meta.param_grads naming its way; a failed process is
# logged and the rest still run. On an H100 (2026-12-24, one round): 308.2 against 345.3 ms.
# Alone:  ONLY=param_grads_ab DEADLINE=330 bash bench/gpu_rest.sh
stage_env_ab param_grads_ab MJX_OCTO_PARAM_GRADS "${AB_WAYS:-pos_dot autodiff}" \
  "${AB_ROUNDS:-2}" 75 train:256:bf16:cudnn bench_octo_b256 0
# octo-base's sampling rows with the two GEMM options given to the sampling program's own compile
# ($MJX_OCTO_SAMPLE_GEMM=cublaslt, mjx_octo/compilation.py) against XLA's defaults, in fresh
# processes in turn (SG_WAYS, space-separated; SG_ROUNDS=2 rounds, the second in reverse order;
# a process ~30-40 s of wall on an H100), each JSON's meta.sample_gemm naming its set. Set
# process-wide as XLA_FLAGS on an H100 (2026-12-24) the options gave b256 sampling 2,727
# samples/s against 2,430 and 2,429; this way on an H200 (2026-12-24) 2,837 and 2,818 against
# 2,541 and 2,521, so they are the GPU's default since (each way here is named explicitly,
# "default" being XLA's own). Each process compiles only sampling programs, so a process
# that also compiles the train step under XLA's defaults (train.octo_ft's in-training eval) is
# not what this measures: XLA's in-process autotuning cache ignores compile options.
# Alone:  ONLY=sample_gemm_ab DEADLINE=200 bash bench/gpu_rest.sh
stage_env_ab sample_gemm_ab MJX_OCTO_SAMPLE_GEMM "${SG_WAYS:-default cublaslt}" \
  "${SG_ROUNDS:-2}" 45 sample_latency:1:bf16:cudnn,sample_throughput:256:bf16:cudnn \
  bench_octo_sample 1
# what Octo's mask costs cuDNN attention: one layer at the b256 step's shapes with the model's
# (B, 1, N, N) mask, a (1, 1, N, N) one, none, and split into key-prefix blocks (bench_attn_mask.py).
# On an H200 (2026-12-25) no mask was 1.55x faster and both splits slower than the whole mask,
# as was the mask as extra query/key features (mask_features, heads padded 64 -> 72).
# Alone:  ONLY=attn_mask DEADLINE=200 bash bench/gpu_rest.sh
stage attn_mask 180 python3 bench/bench_attn_mask.py --out "$R/bench_attn_mask.json"
stage_render  # EGL frames/s, mjr_readPixels against pixel-buffer read-back, side by side
stage demos_10k 150 python3 bench/bench_demos.py --teacher $TEACHER --num-envs 10000 \
  --e2e-episodes 10000 --gl-backend egl --out $R/bench_demos_10k.json
stage_sac  # cold: its cache ($XLA_CACHE, bench/gpu_lib.sh) starts empty each call
stage_sac sac_warm 80  # the second launch: the programs the first one wrote
stage demos 90 python3 bench/bench_demos.py --teacher $TEACHER --num-envs 300 \
  --e2e-episodes 300 --gl-backend egl --out $R/bench_demos.json
rm -rf "$XLA_CACHE.noautotune"  # cold again, like the first launch, but without autotuning
XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_autotune_level=0" stage_sac sac_noautotune 90 \
  "$XLA_CACHE.noautotune"
pack
echo; echo "[gpu_rest] stages:"; cat $R/stages.txt
for f in sac sac_warm sac_noautotune; do echo "--- $f"; grep -h "first eval\|XLA compile" \
  $R/logs/$f.log 2>/dev/null | cut -c1-300; done
for f in param_grads_ab xla_flags_ab sample_gemm_ab; do echo "--- $f runs"
  grep -h "^\[$f\]\|^| train step\|^| sample" $R/logs/$f.log 2>/dev/null | cut -c1-160; done
for f in init ft_bench octo_b256 octo_attn octo_hlo hlo_join norm_grads mlp_epilogue xla_flags_ab \
  param_grads_ab sample_gemm_ab attn_mask render demos_10k demos; do
  echo "--- $f"; tail -n 12 $R/logs/$f.log 2>/dev/null | cut -c1-220; done
