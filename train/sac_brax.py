"""Train the SAC teacher on the vmapped FrankaReach, or evaluate a saved one.

  python -m train.sac_brax --preset sac_cpu --out runs/sac_cpu
  python -m train.sac_brax --preset sac_default --num-envs 512 --seed 1 --out runs/sac
  python -m train.sac_brax --eval-only --load runs/sac --num-eval-envs 1024
"""

from __future__ import annotations

import time

T_LAUNCH = time.time()  # before the heavy imports: wall-clock is measured from launch

import dataclasses  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import shlex  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any, Mapping, Sequence  # noqa: E402

import jax  # noqa: E402

import mjx_octo  # noqa: E402,F401  (installs the jax.device_put_replicated shim)
from mjx_octo.compilation import CompileTimes, enable_compile_cache  # noqa: E402
from mjx_octo.config import cli, write_json  # noqa: E402
from mjx_octo.teacher import checkpoint  # noqa: E402
from mjx_octo.teacher.evaluate import evaluate_teacher  # noqa: E402
from mjx_octo.teacher.policy import load_teacher, make_teacher  # noqa: E402
from mjx_octo.teacher.sac import (EVAL_SUCCESS_KEY, SacConfig, make_env, replay_ratio,  # noqa: E402
                                  train, training_fields)


BRAX_EVAL_KEYS = (EVAL_SUCCESS_KEY, f"{EVAL_SUCCESS_KEY}_std", "eval/episode_reward",
                  "eval/avg_episode_length", "eval/epoch_eval_time")


@dataclasses.dataclass(frozen=True)
class SacBraxArgs(SacConfig):
  """Train (default) or evaluate (--eval-only --load DIR) the brax SAC teacher on FrankaReach."""

  eval_only: bool = False
  """Skip training: load --load and evaluate it on --num-eval-envs envs."""
  load: str | None = None
  """Teacher dir, or a run dir holding teacher/ (for --eval-only)."""
  eval_seed: int = 12345
  """Key of the final / --eval-only evaluation (targets and action noise)."""
  compile_cache: str | None = "~/.cache/mjx_octo/jax"
  """Persistent XLA cache dir shared with train.octo_ft (none or off: off). A warm cache
  shortens the next launch; train_summary.json's train_compile.cache_hits counts the
  programs read back."""


def _log(msg: str) -> None:
  print(f"[sac_brax] {msg}", flush=True)


def _device() -> str:
  d = jax.devices()[0]
  return f"{d.platform}:{getattr(d, 'device_kind', '?')} x{jax.device_count()}"


def _progress_printer(cfg: SacConfig, writer: Any, compile_times: CompileTimes):
  def progress(step: int, m: Mapping[str, float]) -> None:
    success = m.get(EVAL_SUCCESS_KEY)
    phase = compile_times.mark(env_steps=step, wall_s=float(m["wall/elapsed_s"]))
    parts = [f"step {step:>10,}/{cfg.num_timesteps:,}",
             f"{m['wall/sps']:>8,.0f} steps/s",
             f"t {m['wall/elapsed_s']:6.1f}s (XLA compile +{phase['compile_s']:.1f}s)"]
    if "training/sps" in m:
      parts.append(f"train {m['training/sps']:,.0f} steps/s")
    if success is not None:
      mode = "det" if cfg.deterministic_eval else "stoch"
      parts.append(f"eval success {success:.3f} ({mode}, {cfg.num_eval_envs} eps)")
    if "eval/avg_episode_length" in m:
      parts.append(f"len {m['eval/avg_episode_length']:.1f}")
    if "eval/episode_reward" in m:
      parts.append(f"return {m['eval/episode_reward']:.2f}")
    if "training/alpha" in m:
      parts.append(f"alpha {m['training/alpha']:.3g}")
    _log(" | ".join(parts))
    for k, v in m.items():
      writer.add_scalar(k, v, step)
    writer.flush()
  return progress


def _table(results: Mapping[str, Mapping[str, Any]]) -> str:
  rows = ["| mode | episodes | success rate | mean steps to success | mean final distance |",
          "|---|---|---|---|---|"]
  for mode, r in results.items():
    steps = "-" if r["mean_steps_to_success"] is None else f"{r['mean_steps_to_success']:.1f}"
    rows.append(f"| {mode} | {r['num_episodes']} | {r['success_rate']:.4f} | {steps} | "
                f"{r['mean_final_distance']:.4f} |")
  return "\n".join(rows)


def run_eval(args: SacBraxArgs) -> dict[str, Any]:
  if not args.load:
    raise SystemExit("--eval-only needs --load DIR (a teacher dir or a run dir holding teacher/)")
  teacher = load_teacher(args.load)
  _log(f"loaded teacher {checkpoint.resolve(args.load)} (hidden {teacher.network.hidden_layer_sizes}); "
       f"evaluating {args.num_eval_envs} envs x 1 episode, device {_device()}")
  t = time.time()
  results = evaluate_teacher(teacher, make_env(args.episode_length), args.num_eval_envs,
                             seed=args.eval_seed)
  _log(f"eval took {time.time() - t:.1f}s (compile included)")
  print(_table(results), flush=True)
  print(json.dumps({"eval": results}), flush=True)
  return results


def run_train(args: SacBraxArgs, t_launch: float, command: str = "") -> dict[str, Any]:
  from tensorboardX import SummaryWriter

  cfg = SacConfig(**training_fields(args))
  cfg.validate()
  out = Path(cfg.out)
  out.mkdir(parents=True, exist_ok=True)
  write_json(out / checkpoint.CONFIG_FILE, training_fields(cfg))
  _log(f"device {_device()} | num_envs {cfg.num_envs} | {cfg.num_timesteps:,} steps | "
       f"batch {cfg.batch_size} x {cfg.grad_updates_per_step} updates/step "
       f"(replay ratio {replay_ratio(cfg):.1f}) | out {out}")
  cache = enable_compile_cache(args.compile_cache)
  _log(f"XLA compile cache {cache} (--compile-cache none: off)" if cache else
       "XLA compile cache off")
  writer = SummaryWriter(str(out / "tb"))
  try:
    env = make_env(cfg.episode_length)
    with CompileTimes() as compile_times:
      result = train(cfg, env=env, t_launch=t_launch,
                     progress_fn=_progress_printer(cfg, writer, compile_times))
    train_wall = time.time() - t_launch
    _log(f"training's {compile_times.line()}")
    teacher = make_teacher(result.policy_params, result.normalizer, _network_spec(env, cfg), cfg)
    t = time.time()
    final = evaluate_teacher(teacher, env, cfg.num_eval_envs, seed=args.eval_seed)
    eval_wall = time.time() - t
    for mode, r in final.items():
      writer.add_scalar(f"final/{mode}_success_rate", r["success_rate"], result.env_steps)
  finally:
    writer.close()
  summary = {
      "final_eval": final,
      "final_eval_success": final["deterministic"]["success_rate"],
      # brax sums per-step metrics over an episode: only these stay meaningful
      "brax_last_eval": {k: result.metrics[k] for k in BRAX_EVAL_KEYS if k in result.metrics},
      "env_steps": result.env_steps,
      "train_wall_s": train_wall,
      "final_eval_wall_s": eval_wall,
      "time_to_success": result.time_to_success,
      "train_compile": compile_times.summary(),
      "success_threshold": cfg.success_threshold,
      "evals": [{k: e[k] for k in ("env_steps", "wall/elapsed_s", EVAL_SUCCESS_KEY) if k in e}
                for e in result.evals],
      "device": _device(),
      "versions": _versions(),
      "command": command,
  }
  path = checkpoint.save(out / checkpoint.TEACHER_SUBDIR, result.policy_params, result.normalizer,
                         teacher.network, training_fields(cfg), summary)
  summary["total_wall_s"] = time.time() - t_launch
  write_json(out / checkpoint.SUMMARY_FILE, summary)
  _log(f"saved teacher to {path} | train {train_wall:.1f}s (launch to trained, compile included) | "
       f"{result.env_steps:,} env steps")
  if result.time_to_success:
    s = result.time_to_success
    _log(f"first eval >= {cfg.success_threshold:.2f}: {s['eval_success']:.3f} at "
         f"{s['env_steps']:,.0f} steps, {s['wall_s']:.1f}s after launch")
  print(_table(final), flush=True)
  return summary


def _network_spec(env: Any, cfg: SacConfig) -> checkpoint.NetworkSpec:
  return checkpoint.NetworkSpec(obs_size=int(env.observation_size), action_size=int(env.action_size),
                                hidden_layer_sizes=tuple(cfg.hidden_layer_sizes),
                                normalize_observations=cfg.normalize_observations)


def _versions() -> dict[str, str]:
  import brax
  import mujoco
  import orbax.checkpoint as ocp
  return {"python": platform.python_version(), "jax": jax.__version__, "brax": brax.__version__,
          "mujoco": mujoco.__version__, "orbax": getattr(ocp, "__version__", "?")}


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
  """CLI entry; from the command line (argv None) wall-clock counts from process launch."""
  t_launch = T_LAUNCH if argv is None else time.time()
  argv = sys.argv[1:] if argv is None else list(argv)
  args = cli(SacBraxArgs, argv)
  if args.eval_only:
    return run_eval(args)
  return run_train(args, t_launch, shlex.join(["python", "-m", "train.sac_brax", *argv]))


if __name__ == "__main__":
  from mjx_octo.config import ConfigError
  from mjx_octo.teacher.checkpoint import TeacherCheckpointError
  try:
    main()
  except (ConfigError, TeacherCheckpointError, ValueError) as e:
    raise SystemExit(f"train.sac_brax: error: {e}") from None
