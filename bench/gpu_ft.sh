# One device call for the headline (issues 5/6): from-scratch Octo on the default 300 stochastic
# demos, then closed-loop success on seed 0 x 256 episodes beside the teacher (3 seeds). A
# 570-s call ends there (2026-12-20); its later stages (seeds 1-3, so 1024 episodes, issue 6's
# throughput count; the sampler ablations) run only with a longer DEADLINE, and
# bench/gpu_ft_more.sh runs Octo's evals, the zero-shot row and the ablations in a second call on
# the warm machine (with FT_SECS=370, for the recipe's 25K steps, this call ends at the teacher;
# 315 s reached step 22050 on 2026-12-20: the first step's ~30-s compile counts as training).
# Stages run in order of worth, so a short lease (DEADLINE) still gets the headline.
# Usage on the device:  source bench/device_env.sh && FT_SECS=120 bash bench/gpu_ft.sh
# (DEADLINE 570 holds the demos, FT_SECS + 130 s of finetuning, the teacher's eval and Octo's on
# seed 0; FT_SECS=220 on 2026-12-20 ran the stage out at 310 s, before the eval: start-up, compile
# and the held-out passes are outside --time-limit-s, docs/device_runs/2026-12-20_h200_gpu_ft)
# FT_MODEL (octo_small) and FT_SECS (training seconds, --time-limit-s) scale it to the lease;
# DEMO_EPISODES (300, the seed's count) sets the demos: this teacher's episodes are ~3 frames, so
# 300 episodes are ~900 frames, and on CPU 10x the episodes lifted octo_cpu from 12% to 58%.
set -u
R=${BENCH_TMP:-/tmp}/ft PACK=ft
source bench/gpu_lib.sh
TEACHER=mjx_octo/pretrained/teacher_sac
SEEDS=${SEEDS:-0,1,2}  # the teacher; Octo runs seed 0, then MORE_SEEDS
stage demos 120 python3 -m train.collect_demos --preset demos_default --teacher $TEACHER \
  --num-episodes ${DEMO_EPISODES:-300} --out $R/demos --gl-backend egl --no-progress --contact-sheet $R/contact_sheet.png
# 100 fresh episodes on other targets (seed 7919) for the held-out loss beside the train loss
stage val_demos 40 python3 -m train.collect_demos --preset demos_default --teacher $TEACHER \
  --num-episodes 100 --seed 7919 --out $R/val --gl-backend egl --no-progress
VAL=(); [ -f $R/val/meta.json ] && VAL=(--val-dataset "$R/val")
stage ft $(( ${FT_SECS:-120} + 130 )) python3 -m train.octo_ft --preset ft_default --dataset $R/demos \
  --model ${FT_MODEL:-octo_small} --time-limit-s ${FT_SECS:-120} --steps-per-call 50 \
  --num-envs 0 --checkpoint-every 2000 --log-every 500 --no-progress --out $R/ft "${VAL[@]}"
stage eval_teacher 60 python3 -m train.eval --policy teacher --checkpoint $TEACHER --seeds $SEEDS \
  --num-envs 256 --no-progress --video-episodes 0 --out $R/eval_teacher --name "SAC teacher"
stage eval_octo 240 python3 -m train.eval --policy octo --checkpoint $R/ft --seeds 0 \
  --num-envs 256 --gl-backend egl --no-progress --out $R/eval_octo --name "Octo finetuned"
stage_env
stage eval_octo_more 330 python3 -m train.eval --policy octo --checkpoint $R/ft --seeds ${MORE_SEEDS:-1,2,3} \
  --num-envs 256 --gl-backend egl --no-progress --video-episodes 0 --out $R/eval_octo_more \
  --name "Octo finetuned"
stage_octo_ablations $R/ft
stage_octo_base 100 70
done_evals=$(for d in eval_teacher eval_octo eval_octo_more eval_octo_k16 eval_octo_ensemble eval_octo_official; do
  [ -f $R/$d/summary.json ] && echo $R/$d; done)  # a skipped stage leaves no row
[ -n "$done_evals" ] && python3 -m train.eval --tables-from $done_evals > $R/table.md 2>&1
pack
echo; echo "[gpu] stages:"; cat $R/stages.txt
grep -h '"steps"\|status\|steps_per_s_overall\|final_loss\|final_val_loss' $R/ft/results.json 2>/dev/null | head
cat $R/table.md 2>/dev/null
for f in env demos ft; do echo "--- $f"; tail -n 6 $R/logs/$f.log 2>/dev/null | cut -c1-220; done
