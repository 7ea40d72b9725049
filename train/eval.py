"""Closed-loop evaluation sweeps: ``python -m train.eval --policy teacher --checkpoint DIR``.

Runs a policy in ``--num-envs`` FrankaReach envs for each of ``--seeds`` (the same seed gives
every policy the same targets and start states), then writes per-episode CSV/JSON, a summary
with per-seed and pooled success and Wilson 95% CIs, PNG plots, a video of a few episodes
(successes and failures both) and a markdown table, printed last. See docs/EVAL.md.

``--stochastic`` is an alias of ``--no-deterministic`` (the teacher samples its actions).
``--training-curve`` treats ``--checkpoint`` as a run dir and evaluates every checkpoint in it.
``--tables-from DIR ...`` prints one headline table from earlier eval outputs, without running.
``--resume`` reruns only the seeds a cut-short run of the same settings did not finish.
"""

from __future__ import annotations

import dataclasses
import datetime
import importlib
import importlib.util
import json
import math
import sys
import time
from pathlib import Path
from typing import Any, Literal, Sequence

from mjx_octo.config import cli, to_dict, write_json, write_text_atomic


@dataclasses.dataclass
class EvalConfig:
  """Closed-loop evaluation of one policy over seeds (python -m train.eval)."""
  policy: str = "random"  # random | teacher | octo | octo-zero-shot | any registered loader
  checkpoint: str | None = None  # teacher dir, Octo checkpoint dir, or run dir (--training-curve)
  seeds: str = "0,1,2"  # comma-separated; each seed is an independent set of episodes
  num_envs: int = 256  # episodes per seed, all run at once
  max_steps: int = 200  # episode cap (the env's truncation)
  out: str = "runs/eval"
  name: str | None = None  # label in tables and files; default: the policy's own name
  deterministic: bool = True  # teacher: mean action; --stochastic samples
  actions_per_chunk: int = 1  # Octo: actions executed from each predicted chunk
  sampler: str = "clip-x0"  # Octo diffusion update: clip-x0 (predicted x0 clipped) | official
  num_samples: int = 1  # Octo: average this many denoised chunks per step (less sampling noise)
  # Octo: temporal ensembling (octo's TemporalEnsembleWrapper): a chunk every step, the action the
  # weighted mean of what the last action_horizon chunks predicted for this step
  ensemble: bool = False
  ensemble_exp_weight: float = 0.0  # with --ensemble: 0 = plain mean; > 0 weights older chunks more
  video_episodes: int = 4  # episodes in the MP4 (half failures when there are any); 0 = none
  video_fps: int = 20
  gl_backend: str = "osmesa"  # osmesa (CPU) or egl (GPU hosts)
  num_render_workers: int | None = None  # None: one per core
  render_readback: Literal["auto", "sync", "pbo"] = "auto"  # frames out of GL; auto: pbo on egl, sync on osmesa
  shadows: bool | None = None  # None: as the training frames were; True/False: a deliberate look shift
  training_curve: bool = False  # evaluate every checkpoint of the run dir --checkpoint
  policy_module: tuple[str, ...] = ()  # extra modules to import; they may register loaders
  tables_from: tuple[str, ...] = ()  # print a headline table from these eval dirs and exit
  progress: bool = True
  # reuse the seeds that a cut-short run of the same settings and checkpoint finished
  # (OUT/partial/, written as each seed ends; a finished sweep removes it)
  resume: bool = False
  preset: str | None = None  # set by --preset (provenance only)


def parse_seeds(text: str) -> list[int]:
  try:
    seeds = [int(s) for s in str(text).replace(" ", "").split(",") if s != ""]
  except ValueError:
    raise SystemExit(f"--seeds {text!r}: expected comma-separated integers such as 0,1,2") from None
  if not seeds:
    raise SystemExit("--seeds: need at least one seed")
  if len(set(seeds)) != len(seeds):
    raise SystemExit(f"--seeds {text!r}: repeated seeds would count the same episodes twice")
  return seeds


def _read_losses(run_dir: Path, key: str = "loss") -> dict[int, float]:
  """Loss by step from ``metrics.jsonl`` lines ``{"step": int, key: float}`` (``loss``, or the
  held-out ``val_loss`` that ``train.octo_ft --val-episodes`` logs)."""
  for name in ("metrics.jsonl", "train_log.jsonl", "log.jsonl"):
    p = run_dir / name
    if p.exists():
      out = {}
      for line in p.read_text().splitlines():
        try:
          d = json.loads(line)
          out[int(d["step"])] = float(d[key])
        except (ValueError, KeyError, TypeError):
          continue
      return out
  return {}


def _nearest_loss(losses: dict[int, float], step: int) -> float | None:
  le = [s for s in losses if s <= step]
  return losses[max(le)] if le else None


def _code_roots(policy_modules: Sequence[str] = ()) -> list[Path]:
  """The packages an episode runs through, and any --policy-module's own files, for --resume's
  fingerprint."""
  roots = []
  for name in ("mjx_octo", "render", "train", *policy_modules):
    spec = importlib.util.find_spec(name)
    if spec is None:
      continue
    if spec.submodule_search_locations:  # a package: all of it
      roots += [Path(p) for p in spec.submodule_search_locations]
    elif spec.origin and Path(spec.origin).is_file():  # a module: its file
      roots.append(Path(spec.origin))
  return roots


def _open_renderer(cfg: EvalConfig, policy: Any, needs_images: bool) -> Any:
  """The batch renderer in the look the policy trained on, unless --shadows shifts it."""
  from render.batch_renderer import BatchRenderer
  trained_look = dict(getattr(policy, "render_kwargs", None) or {})
  look = {**trained_look, **({} if cfg.shadows is None else {"shadows": cfg.shadows})}
  renderer = BatchRenderer(num_workers=cfg.num_render_workers, backend=cfg.gl_backend,
                           readback=cfg.render_readback, **look)
  if look != trained_look and needs_images:
    print(f"[eval] --shadows {cfg.shadows}: rendering {renderer.look}, not the training "
          f"frames' look {trained_look or '(renderer defaults)'}: a deliberate visual shift",
          flush=True)
  elif trained_look:
    print(f"[eval] rendering as the training frames were: {renderer.look} "
          "(offsamples None = the model's MSAA)", flush=True)
  return renderer


def _device_desc() -> dict[str, Any]:
  import jax
  d = jax.devices()[0]
  return {"platform": d.platform, "device_kind": getattr(d, "device_kind", ""),
          "count": jax.device_count(), "jax": jax.__version__}


def tables_from(dirs: Sequence[str]) -> str:
  from mjx_octo.evaluation.tables import headline_table
  rows = []
  for d in dirs:
    p = Path(d) / "summary.json"
    if not p.exists():
      raise SystemExit(f"--tables-from {d}: no summary.json (run python -m train.eval --out {d})")
    s = json.loads(p.read_text())
    rows.append({"policy": s["name"], "pooled": s["pooled"], "info": s.get("info")})
  return headline_table(rows)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
  argv = list(sys.argv[1:] if argv is None else argv)
  argv = ["--no-deterministic" if a == "--stochastic" else a for a in argv]
  cfg = cli(EvalConfig, argv, description=__doc__)
  if cfg.tables_from:
    table = tables_from(cfg.tables_from)
    print(table)
    return {"table": table}
  return run(cfg)


def run(cfg: EvalConfig) -> dict[str, Any]:
  """Evaluate, write every output into ``cfg.out``, print the tables; returns the summary."""
  from mjx_octo.evaluation import episodes as ep_io
  from mjx_octo.evaluation import partial, plots, tables, video
  from mjx_octo.evaluation.closed_loop import env_constants, run_seeds
  from mjx_octo.evaluation.policies import build_policy, list_checkpoints, policy_info
  from mjx_octo.evaluation.stats import pooled_stats

  from mjx_octo.compilation import sample_gemm_asked
  from mjx_octo.config import ConfigError

  t_start = time.perf_counter()
  try:
    sample_gemm_asked()  # a bad $MJX_OCTO_SAMPLE_GEMM fails before any env or model is built
  except ConfigError as e:
    raise SystemExit(f"train.eval: {e}") from e
  seeds = parse_seeds(cfg.seeds)
  if cfg.num_envs < 1:
    raise SystemExit(f"--num-envs must be >= 1, got {cfg.num_envs}")
  if cfg.num_samples < 1:
    raise SystemExit(f"--num-samples must be >= 1, got {cfg.num_samples}")
  for mod in cfg.policy_module:
    importlib.import_module(mod)
  out = Path(cfg.out)
  out.mkdir(parents=True, exist_ok=True)
  success_dist, _ = env_constants()

  if cfg.training_curve:
    if not cfg.checkpoint:
      raise SystemExit("--training-curve needs --checkpoint RUN_DIR")
    ckpts = list_checkpoints(cfg.policy, cfg.checkpoint)
    losses = _read_losses(Path(cfg.checkpoint))
    val_losses = _read_losses(Path(cfg.checkpoint), "val_loss")
    for c in ckpts:
      c.setdefault("loss", _nearest_loss(losses, c["step"]))
      c.setdefault("val_loss", _nearest_loss(val_losses, c["step"]))
  else:
    ckpts = [{"step": None, "checkpoint": cfg.checkpoint, "loss": None}]

  if not cfg.ensemble and cfg.ensemble_exp_weight != 0.0:
    raise SystemExit(f"--ensemble-exp-weight {cfg.ensemble_exp_weight} needs --ensemble")
  if cfg.ensemble and cfg.actions_per_chunk != 1:
    raise SystemExit(f"--ensemble samples a chunk every step; it cannot be combined with "
                     f"--actions-per-chunk {cfg.actions_per_chunk}")
  if not (math.isfinite(cfg.ensemble_exp_weight) and cfg.ensemble_exp_weight >= 0):
    raise SystemExit(f"--ensemble-exp-weight must be a finite number >= 0, got "
                     f"{cfg.ensemble_exp_weight}")
  options = dict(deterministic=cfg.deterministic, actions_per_chunk=cfg.actions_per_chunk,
                 sampler=cfg.sampler, num_samples=cfg.num_samples,
                 ensemble=cfg.ensemble_exp_weight if cfg.ensemble else None, seed=seeds[0])
  fp = partial.fingerprint(to_dict(cfg), out, code_roots=_code_roots(cfg.policy_module))
  if not cfg.resume:
    partial.clear(out)  # so a later --resume never takes a seed from before this run
  reused: list[dict[str, Any]] = []

  def saved_seeds(step: int | None) -> dict[int, Any]:
    if not cfg.resume:
      return {}
    found = {}
    for seed in seeds:
      r, why = partial.load(out, seed, step, fp)
      if r is not None:
        found[seed] = r
        reused.append({"seed": seed, "checkpoint_step": step})
      if why != "none saved":
        print(f"[eval] --resume, seed {seed}: {why}", flush=True)
    return found

  renderer = None
  curve, records, results, policy = [], [], [], None
  try:
    for i, c in enumerate(ckpts):
      last = i == len(ckpts) - 1
      saved = saved_seeds(c["step"])
      if not last and len(saved) == len(seeds):
        # a training curve's earlier checkpoint with every seed saved: no policy to build
        print(f"[eval] checkpoint step {c['step']}: all {len(seeds)} seed(s) reused", flush=True)
        res = [saved[seed] for seed in seeds]
      else:
        policy = build_policy(cfg.policy, c["checkpoint"], **options)
        if cfg.num_samples > 1 and not hasattr(policy, "num_samples"):
          raise SystemExit(f"--num-samples {cfg.num_samples}: --policy {cfg.policy} does not "
                           "sample diffusion chunks (Octo policies only)")
        if cfg.ensemble and not hasattr(policy, "ensemble"):
          raise SystemExit(f"--ensemble: --policy {cfg.policy} predicts no action chunks "
                           "(Octo policies only)")
        needs_images = bool(policy.needs_images)
        if renderer is None and (needs_images or (last and cfg.video_episodes > 0)):
          renderer = _open_renderer(cfg, policy, needs_images)
        tag = f" checkpoint step {c['step']}" if c["step"] is not None else ""
        print(f"[eval] {cfg.name or policy.name}{tag}: {len(seeds)} seed(s) x {cfg.num_envs} "
              f"envs, cap {cfg.max_steps} steps", flush=True)
        res = run_seeds(policy, seeds, cfg.num_envs, renderer=renderer if needs_images else None,
                        max_steps=cfg.max_steps, progress=cfg.progress, checkpoint_step=c["step"],
                        reuse=saved.get if cfg.resume else None,
                        on_result=lambda r: partial.save_or_warn(out, r, fp))
      for r in res:
        if cfg.name:
          r.policy = cfg.name
        records += r.records()
        s = r.stats()
        again = {"seed": r.seed, "checkpoint_step": c["step"]} in reused
        print(f"[eval]   seed {r.seed}: {s.fmt()}  mean steps "
              f"{'—' if s.mean_steps is None else f'{s.mean_steps:.1f}'}  ({r.wall_s:.1f}s"
              f"{', reused' if again else ''})", flush=True)
      pooled = pooled_stats([(r.success, r.steps, r.final_distance) for r in res])
      curve.append({"step": c["step"], "checkpoint": c["checkpoint"], "loss": c.get("loss"),
                    "val_loss": c.get("val_loss"), "pooled": pooled.to_dict(), "per_seed": [r.summary() for r in res]})
      results = res  # the last checkpoint's episodes feed the plots and the video

    name = cfg.name or policy.name
    per_seed = [r.summary() for r in results]
    pooled = pooled_stats([(r.success, r.steps, r.final_distance) for r in results])
    files: dict[str, str] = {}
    meta = {"policy": name, "config": to_dict(cfg), "success_dist": success_dist}
    ep_io.write_csv(out / "episodes.csv", records)
    ep_io.write_json(out / "episodes.json", records, meta)
    files.update(episodes_csv="episodes.csv", episodes_json="episodes.json")

    import numpy as np
    succ = np.concatenate([r.success for r in results])
    steps = np.concatenate([r.steps for r in results])
    plots.steps_histogram({name: steps[succ]}, out / "steps_hist.png", cfg.max_steps)
    plots.distance_scatter(np.concatenate([r.start_distance for r in results]),
                           np.concatenate([r.final_distance for r in results]), succ,
                           out / "distance_scatter.png", success_dist,
                           title=f"{name}: final vs start distance")
    files.update(steps_hist="steps_hist.png", distance_scatter="distance_scatter.png")
    if cfg.training_curve:
      plots.success_curve(curve, out / "success_curve.png", title=f"{name}: success vs training step")
      files["success_curve"] = "success_curve.png"
    if cfg.video_episodes > 0 and renderer is not None:
      vpath, picks = video.write_episodes_video(out / "episodes.mp4", results, renderer,
                                                cfg.video_episodes, cfg.video_fps)
      files["video"] = vpath.name
      files["video_episodes"] = [{"seed": results[ri].seed, "episode": ei,
                                  "success": bool(results[ri].success[ei])} for ri, ei in picks]
  finally:
    if renderer is not None:
      renderer.close()

  info = policy_info(policy)
  summary = {
      "name": name, "policy": cfg.policy, "checkpoint": cfg.checkpoint, "seeds": seeds,
      "num_envs": cfg.num_envs, "max_steps": cfg.max_steps, "success_dist": success_dist,
      "deterministic": cfg.deterministic, "info": info, "per_seed": per_seed,
      "pooled": pooled.to_dict(), "curve": curve if cfg.training_curve else None,
      "files": files, "device": _device_desc(), "config": to_dict(cfg),
      "render": None if renderer is None else renderer.look,
      "reused_seeds": reused,  # --resume: seeds taken from a cut-short run's partial/ files
      "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
      "wall_s": time.perf_counter() - t_start,
  }
  headline = tables.headline_table([{"policy": name, "pooled": pooled, "info": info}])
  seed_table = tables.per_seed_table(name, per_seed, pooled)
  md = [f"# Eval: {name}", "", seed_table, ""]
  if cfg.training_curve:
    md += [tables.curve_table(curve), ""]
  md += [headline, ""]
  write_text_atomic(out / "results.md", "\n".join(md))
  files["results_md"] = "results.md"
  write_json(out / "summary.json", summary)
  partial.clear(out)
  print(f"[eval] wrote {out}/: {', '.join(v for v in files.values() if isinstance(v, str))}, summary.json")
  print()
  print(seed_table)
  if cfg.training_curve:
    print()
    print(tables.curve_table(curve))
  print()
  print(headline, flush=True)
  return summary


if __name__ == "__main__":
  main()
