# One device call for one recipe variant of the headline, scored where the headline is: 300
# stochastic teacher demos (seed 0), octo-small from scratch with the seed's recipe for 25K steps
# (FT_SECS caps the training seconds), then closed-loop success on EVAL_ENVS new episodes of
# EVAL_SEED evaluated inside train.octo_ft at the end (same process, no second model build).
# Two calls of this script with different variants score the very same episodes.
#   DEMO_NOISE   DART noise std of the executed actions (collect_demos --action-noise; 0 = plain)
#   PROPRIO      none | qpos | qpos_qvel (octo_ft --proprio)
#   EVAL_EVERY   0 = only the final eval (each eval of 512 envs costs ~60 s)
# Usage on the device:
#   source bench/device_env.sh && DEMO_NOISE=1.0 DEADLINE=585 bash bench/gpu_variant.sh
# Budget (H200, 2026-12-20 figures): demos ~25 s, finetune start-up and export ~95 s, 25K steps
# ~350 s (30 s compile, then ~79 steps/s), the final eval of 512 envs ~70 s. On an H100
# (2026-12-21): ~35 s to the first steps, 74 steps/s, the eval 84 s; the stage then ran out while
# writing the episode GIF, before results.json (the checkpoint, export and eval JSON were on
# disk). So the GIF is off by default now (VIDEO_EPISODES; gpu_ft_more.sh writes one).
#   RENDER_READBACK  auto | sync | pbo (--render-readback). The 2026-12-21 DART run predates
#                    auto (pbo on EGL) and read back with sync: its twin should pass sync.
set -u
R=${BENCH_TMP:-/tmp}/var_${VARIANT:-v} PACK=variant_${VARIANT:-v}
source bench/gpu_lib.sh
TEACHER=mjx_octo/pretrained/teacher_sac
stage demos 120 python3 -m train.collect_demos --preset demos_default --teacher $TEACHER \
  --num-episodes ${DEMO_EPISODES:-300} --action-noise ${DEMO_NOISE:-0} --out $R/demos \
  --render-readback ${RENDER_READBACK:-auto} \
  --gl-backend egl --no-progress --contact-sheet $R/contact_sheet.png
stage ft $(( ${FT_SECS:-360} + 200 )) python3 -m train.octo_ft --preset ft_default --dataset $R/demos \
  --model ${FT_MODEL:-octo_small} --proprio ${PROPRIO:-none} --time-limit-s ${FT_SECS:-360} \
  --steps-per-call 50 --checkpoint-every 5000 --log-every 500 --num-envs ${EVAL_ENVS:-512} \
  --eval-seed ${EVAL_SEED:-1} --eval-every ${EVAL_EVERY:-0} --video-episodes ${VIDEO_EPISODES:-0} \
  --render-readback ${RENDER_READBACK:-auto} --no-progress --out $R/ft
cp $R/ft/eval/*.json $R/ 2>/dev/null
pack
echo; echo "[gpu] stages:"; cat $R/stages.txt
python3 - "$R" "${VARIANT:-v}" <<'EOF'
import json, sys, pathlib
r, name = pathlib.Path(sys.argv[1]), sys.argv[2]
meta = json.loads((r / "demos/meta.json").read_text()) if (r / "demos/meta.json").is_file() else {}
res = json.loads((r / "ft/results.json").read_text()) if (r / "ft/results.json").is_file() else {}
print(f"ft: steps {res.get('steps')} status {res.get('status')} train_s {res.get('train_s')} "
      f"total_s {res.get('total_s')} final_loss {res.get('final_loss')}")
print("| variant | demo frames | checkpoint step | success | 95% CI | mean steps | episodes/s |")
print("|---|---|---|---|---|---|---|")
for e in res.get("evals", []):
  f = lambda k, m=100: "?" if e.get(k) is None else f"{m * e[k]:.1f}"
  print(f"| {name} | {meta.get('num_frames', '?')} | {e['step']} | {f('success_rate')}% | "
        f"[{f('ci_low')}, {f('ci_high')}] | {f('mean_steps', 1)} | {f('episodes_per_s', 1)} |")
EOF
