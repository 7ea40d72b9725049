"""The README's main job: every stage of mjx_octo at a small CPU scale, ending in a results table.

  teacher (shipped GPU-trained SAC checkpoint, or a brief CPU SAC run)
  -> stochastic demos rendered from both cameras -> Octo (tiny, from scratch) finetuning
  -> closed-loop eval of teacher / Octo finetuned / Octo zero-shot / random on the same episodes.

Each stage is the same entry point a user runs by hand (``train.sac_brax``, ``train.collect_demos``,
``train.octo_ft``, ``train.eval``), called in-process with a CPU preset. Scale flags such as
``--num-episodes`` and ``--ft-steps`` override the presets.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import sys
import time
from pathlib import Path
from typing import Any, Sequence

from mjx_octo.config import cli, to_dict, write_json, write_text_atomic

SHIPPED_TEACHER = Path(__file__).resolve().parents[1] / "mjx_octo" / "pretrained" / "teacher_sac"


@dataclasses.dataclass
class PipelineConfig:
  """Small-scale end-to-end run (python -m train.pipeline)."""
  out: str = "runs/pipeline"
  seed: int = 0
  teacher: str | None = None  # a teacher dir; None: the shipped one, else train briefly on CPU
  train_teacher: bool = False  # train a fresh (weak) CPU teacher even if one ships
  sac_preset: str = "sac_cpu"
  demos_preset: str = "demos_cpu"
  num_episodes: int = 100  # demo episodes (~3 frames each: the teacher reaches in ~3 steps)
  demo_steps: int = 200  # cap per demo episode
  ft_preset: str = "ft_cpu"
  ft_steps: int = 2000  # finetuning steps for octo_cpu (~0.1-0.15 s each at batch 8 on 2 cores)
  ft_batch: int = 8
  eval_envs: int = 16  # episodes per policy (same seed, so identical episodes for every policy)
  eval_seed: int = 1000
  eval_max_steps: int = 200
  gl_backend: str = "osmesa"
  num_render_workers: int = 2
  overwrite: bool = True  # replace an earlier pipeline run in --out
  preset: str | None = None


def _stage(name: str) -> float:
  print(f"\n=== [pipeline] {name} ===", flush=True)
  return time.perf_counter()


def _teacher(cfg: PipelineConfig, out: Path, timings: dict[str, float]) -> tuple[str, str]:
  if cfg.teacher:
    return cfg.teacher, f"given: {cfg.teacher}"
  if SHIPPED_TEACHER.exists() and not cfg.train_teacher:
    prov = SHIPPED_TEACHER / "PROVENANCE.md"
    print(f"[pipeline] using the shipped GPU-trained teacher {SHIPPED_TEACHER} "
          f"({prov.name} records its command, seed and eval)", flush=True)
    return str(SHIPPED_TEACHER), "shipped (GPU-trained SAC)"
  from train import sac_brax
  t0 = _stage("teacher: brief SAC run on CPU (no shipped teacher; expect a weak teacher)")
  sac_brax.main(["--preset", cfg.sac_preset, "--out", str(out / "sac"), "--seed", str(cfg.seed)])
  timings["teacher"] = time.perf_counter() - t0
  return str(out / "sac"), f"CPU SAC ({cfg.sac_preset})"


def run(cfg: PipelineConfig) -> dict[str, Any]:
  out = Path(cfg.out)
  if out.exists() and cfg.overwrite:
    shutil.rmtree(out)
  out.mkdir(parents=True, exist_ok=True)
  write_json(out / "pipeline_config.json", to_dict(cfg))
  timings: dict[str, float] = {}
  t_all = time.perf_counter()

  teacher_dir, teacher_desc = _teacher(cfg, out, timings)

  from train import collect_demos
  t0 = _stage(f"demos: {cfg.num_episodes} stochastic teacher episodes, overhead 256² + wrist 128²")
  collect_demos.main(["--preset", cfg.demos_preset, "--teacher", teacher_dir,
                      "--out", str(out / "demos"), "--num-episodes", str(cfg.num_episodes),
                      "--num-steps", str(cfg.demo_steps), "--seed", str(cfg.seed),
                      "--gl-backend", cfg.gl_backend, "--num-workers", str(cfg.num_render_workers)])
  timings["demos"] = time.perf_counter() - t0

  from train import octo_ft
  t0 = _stage(f"finetune: octo_cpu from scratch (no pretrained weights offline), {cfg.ft_steps} steps at batch {cfg.ft_batch}")
  ft = octo_ft.main(["--preset", cfg.ft_preset, "--dataset", str(out / "demos"),
                     "--out", str(out / "octo_ft"), "--num-steps", str(cfg.ft_steps),
                     "--batch-size", str(cfg.ft_batch), "--num-envs", "0", "--seed", str(cfg.seed)])
  timings["finetune"] = time.perf_counter() - t0
  octo_ckpt = ft.get("export") or str(out / "octo_ft" / "export")

  from train import eval as eval_cli
  common = ["--seeds", str(cfg.eval_seed), "--num-envs", str(cfg.eval_envs),
            "--max-steps", str(cfg.eval_max_steps), "--gl-backend", cfg.gl_backend,
            "--num-render-workers", str(cfg.num_render_workers), "--video-episodes", "0"]
  evals = [("teacher", ["--policy", "teacher", "--checkpoint", teacher_dir, "--name", "SAC teacher"]),
           ("octo_ft", ["--policy", "octo", "--checkpoint", octo_ckpt, "--name", "Octo finetuned (octo_cpu, from scratch)",
                        "--video-episodes", "2"]),
           ("octo_zero_shot", ["--policy", "octo-zero-shot", "--checkpoint", octo_ckpt,
                               "--name", "Octo zero-shot (untrained head)"]),
           ("random", ["--policy", "random", "--name", "random"])]
  dirs = []
  for tag, args in evals:
    t0 = _stage(f"eval: {tag} on {cfg.eval_envs} episodes (seed {cfg.eval_seed})")
    eval_cli.main(args + common + ["--out", str(out / "eval" / tag)])
    timings[f"eval_{tag}"] = time.perf_counter() - t0
    dirs.append(str(out / "eval" / tag))

  timings["total"] = time.perf_counter() - t_all
  table = eval_cli.tables_from(dirs)
  summary = {"teacher": teacher_desc, "octo_checkpoint": octo_ckpt, "timings_s": timings,
             "eval_dirs": dirs, "table": table}
  write_json(out / "pipeline_summary.json", summary)
  write_text_atomic(
      out / "RESULTS.md",
      f"# Pipeline results (CPU small scale)\n\nTeacher: {teacher_desc}. Octo: octo_cpu, trained from "
      f"scratch for {cfg.ft_steps} steps (no pretrained weights offline).\n\n{table}\n")
  print(f"\n[pipeline] outputs in {out}/ (RESULTS.md, eval/*/episodes.csv, octo_ft/, demos/)")
  print("[pipeline] stage times: " + ", ".join(f"{k} {v:.0f}s" for k, v in timings.items()))
  print(f"\nResults ({cfg.eval_envs} episodes per policy, identical targets; 95% Wilson CIs)\n")
  print(table, flush=True)
  return summary


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
  return run(cli(PipelineConfig, argv, description=__doc__))


if __name__ == "__main__":
  main()
  sys.exit(0)
