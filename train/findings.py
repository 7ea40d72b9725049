"""The seed's findings as one-command experiments: ``python -m train.findings --preset NAME``.

One experiment = one shared teacher and a list of VARIANTS. For each variant, in order:

  demos    ``train.collect_demos`` (a dataset is reused by every variant whose demo settings match)
  finetune ``train.octo_ft`` with the variant's overrides (``--num-envs 0``: no eval of its own;
           variants whose demos and finetune settings match share one run, so a variant that
           changes only the eval costs an eval, not a training run)
  eval     ``train.eval --policy octo --checkpoint <ft run>/export`` on the experiment's seeds,
           so every variant is scored on the very same episodes

then one table (variant | demos | final train loss | success ± 95% Wilson CI | mean steps) in
``OUT/FINDINGS.md`` and ``OUT/findings.json``, a PNG of final train loss against success, and the
table printed last. The loss sits next to success on purpose: loss is not an eval metric.
``--val-episodes N`` collects N fresh teacher episodes once, gives them to every finetune as
``--val-dataset``, and adds the held-out loss (demos no variant trains on) beside the train loss.

A variant is a JSON object of overrides for the stages' own configs (flags of the same name):

  {"name": "overhead only", "demos": {"num_episodes": 300}, "ft": {"cameras": ["primary"]},
   "eval": {"actions_per_chunk": 2}}

Top-level ``demos`` / ``ft`` / ``eval`` objects apply to every variant (a variant's own
values win). Variants live in the preset JSON (``configs/finding_*.json``, or ``--preset
my.json``). Rerunning the same command reuses every finished stage and resumes an
interrupted finetune; ``--fresh`` starts over. See docs/FINDINGS.md.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import json
import math
import re
import shlex
import shutil
import sys
import time
import typing
from pathlib import Path
from typing import Any, Mapping, Sequence

import tyro

from mjx_octo.config import (ConfigError, cli, find_preset, to_dict, write_json,
                             write_text_atomic)

SHIPPED_TEACHER = Path(__file__).resolve().parents[1] / "mjx_octo" / "pretrained" / "teacher_sac"
STAGES = ("demos", "ft", "eval")
VARIANT_KEYS = ("name", "note", "group", *STAGES)
STAGE_FILE = "findings_stage.json"  # the args a finished stage ran with (reuse on rerun)
# Set by this tool for every variant, or top-level fields of FindingsConfig: not overridable.
RESERVED = {
    "demos": {"teacher": "teacher", "out": "out", "overwrite": "fresh", "preset": None},
    "ft": {"dataset": None, "out": "out", "preset": "ft_preset", "val_dataset": "val_episodes"},
    "eval": {"policy": None, "checkpoint": None, "out": "out", "seeds": "seeds",
             "num_envs": "num_envs", "training_curve": None, "tables_from": None, "preset": None},
}
# Demo settings that do not change the data: left out of the dataset's cache key.
DEMOS_OPERATIONAL = {"num_workers", "progress", "fsync", "chunk_size", "contact_sheet"}
TABLE_COLUMNS = ("variant", "demos (episodes, frames, mode)", "final train loss",
                 "success ± 95% CI", "mean steps")
VAL_COLUMN = "held-out loss"  # after the train loss, when the finetunes logged val_loss
VAL_SEED_OFFSET = 7919  # the held-out demos' seed is demo_seed + this: targets no variant trains on
# Part of every dataset's cache key; bumped when collect_demos draws other episodes for the same
# flags, so an --out holding older datasets is not reused (2: demos' own reset stream, 2026-12-20).
DEMO_EPISODES_VERSION = 2

Overrides = tyro.conf.Suppress[dict[str, Any]]


@dataclasses.dataclass
class FindingsConfig:
  """One finding: shared teacher -> per variant demos, finetune, eval on the same seeds -> table."""
  out: str = "runs/findings"  # experiment dir: demos/, per-variant dirs, findings.json, FINDINGS.md
  teacher: str | None = None  # teacher dir; None: the shipped mjx_octo/pretrained/teacher_sac
  seeds: str = "0,1,2"  # eval seeds, the same for every variant (identical episodes)
  num_envs: int = 256  # eval episodes per seed
  eval_max_steps: int = 200  # eval episode cap
  model: str = "octo_small"  # train.octo_ft --model
  ft_preset: str = "ft_default"  # train.octo_ft --preset
  ft_steps: int = 25_000  # train.octo_ft --num-steps
  batch_size: int = 16  # train.octo_ft --batch-size
  seed: int = 0  # train.octo_ft --seed (init, data order, noise)
  gl_backend: str = "osmesa"  # osmesa (CPU) or egl (GPU hosts): demos and eval rendering
  num_render_workers: int | None = None  # render processes for demos and eval; None: one per core
  num_episodes: int = 300  # demo episodes (a variant's demos.num_episodes wins)
  deterministic_demos: bool = False  # teacher mean actions instead of samples
  # >0: collect this many fresh teacher episodes once (seed demo_seed + 7919, stochastic, the
  # experiment's common demo settings: top-level fields and "demos", not a variant's own) and pass
  # them to every finetune as --val-dataset: the table gains the held-out loss beside the train loss
  val_episodes: int = 0
  demo_seed: int = 0  # train.collect_demos --seed
  demo_steps: int | None = None  # demo episode cap; None: the env's MAX_STEPS
  title: str = ""  # heading of FINDINGS.md
  expectation: str = ""  # what the seed found; shown next to the table
  fresh: bool = False  # delete --out first instead of reusing finished stages
  # comma-separated variant names or dir names (e.g. "deterministic_demos"): run only these, in
  # the preset's order; for a short lease, or one variant again. Empty: every variant
  only: str = ""
  progress: bool = True  # tqdm bars in demos and eval
  # Overrides for every variant ({"field": value} of CollectDemosConfig / FinetuneConfig /
  # EvalConfig), and the variants themselves; set in the preset JSON.
  demos: Overrides = dataclasses.field(default_factory=dict)
  ft: Overrides = dataclasses.field(default_factory=dict)
  eval: Overrides = dataclasses.field(default_factory=dict)
  variants: tyro.conf.Suppress[tuple[dict[str, Any], ...]] = ()
  preset: str | None = None  # set by --preset


# ------------------------------------------------------------------ overrides -> flags


def _stage_config(stage: str) -> type:
  """The dataclass whose fields a stage's overrides name (imports no JAX)."""
  if stage == "demos":
    from train.collect_demos import CollectDemosConfig
    return CollectDemosConfig
  if stage == "ft":
    from mjx_octo.finetune.config import FinetuneConfig
    return FinetuneConfig
  if stage == "eval":
    from train.eval import EvalConfig
    return EvalConfig
  raise ConfigError(f"unknown stage {stage!r} (stages: {', '.join(STAGES)})")


def _flag(prefix: str, key: str) -> str:
  return "--" + prefix + key.replace("_", "-")


def _is_plain_bool(tp: Any) -> bool:
  return tp is bool


def to_flags(overrides: Mapping[str, Any], cls: type, where: str, prefix: str = "") -> list[str]:
  """CLI flags for ``cls``'s tyro parser from ``{"field": value}``, checking every key.

  Lists become repeated values (``--cameras primary wrist``), a ``bool`` field becomes
  ``--flag`` / ``--no-flag``, nested dicts become dotted flags (``--optim.lr 0.0001``), None
  becomes ``None``. Unknown keys raise ConfigError naming ``where`` and the key.
  """
  if not isinstance(overrides, Mapping):
    raise ConfigError(f"{where}: expected an object of {cls.__name__} fields, got "
                      f"{type(overrides).__name__}")
  fields = {f.name: f for f in dataclasses.fields(cls)}
  hints = typing.get_type_hints(cls)
  flags: list[str] = []
  for raw_key, value in overrides.items():
    if raw_key.startswith("_"):  # comments such as "_doc"
      continue
    key = raw_key.replace("-", "_")
    if key not in fields:
      raise ConfigError(f"{where}: unknown key {prefix + raw_key!r} for {cls.__name__} "
                        f"(fields: {', '.join(fields)})")
    tp = hints[key]
    if dataclasses.is_dataclass(tp):
      if not isinstance(value, Mapping):
        raise ConfigError(f"{where}: {prefix + key!r} is a group of {tp.__name__} fields; give an "
                          f"object such as {{\"{dataclasses.fields(tp)[0].name}\": ...}}")
      flags += to_flags(value, tp, where, prefix=f"{prefix}{key}.")
    elif isinstance(value, Mapping):
      raise ConfigError(f"{where}: {prefix + key!r} is not a group of fields; got an object")
    elif isinstance(value, bool) and _is_plain_bool(tp):
      flags.append(_flag(prefix, key) if value else _flag(prefix, "no_" + key))
    elif isinstance(value, (list, tuple)):
      flags += [_flag(prefix, key), *(str(v) for v in value)]
    else:
      flags += [_flag(prefix, key), "None" if value is None else str(value)]
  return flags


def check_variants(variants: Sequence[Any], where: str,
                   common: Mapping[str, Mapping[str, Any]] | None = None) -> list[dict[str, Any]]:
  """Validate the variants (and the common overrides); returns them with a ``slug`` each.

  Every key is checked against the stage's config, and keys that this tool sets itself
  (``out``, ``dataset``, ``seeds``...) are refused, naming ``where`` (the preset file).
  """
  def stage_overrides(stage: str, value: Any, at: str) -> dict[str, Any]:
    cls = _stage_config(stage)
    if not isinstance(value, Mapping):
      raise ConfigError(f"{at}: expected an object of {cls.__name__} fields, got "
                        f"{type(value).__name__}")
    for key in value:
      norm = key.replace("-", "_")
      if norm in RESERVED[stage]:
        top = RESERVED[stage][norm]
        how = f"set the top-level {top!r} instead" if top else "train.findings sets it"
        raise ConfigError(f"{at}: key {key!r} cannot be overridden ({how})")
    to_flags(value, cls, at)  # raises on unknown keys
    return dict(value)

  for stage, value in (common or {}).items():
    stage_overrides(stage, value, f"{where}: {stage}")
  if not variants:
    raise ConfigError(f"{where}: no variants; a finding needs a list under \"variants\", e.g. "
                      '[{"name": "overhead only", "ft": {"cameras": ["primary"]}}]')
  out, slugs = [], {}
  for i, v in enumerate(variants):
    at = f"{where}: variants[{i}]"
    if not isinstance(v, Mapping):
      raise ConfigError(f"{at}: expected an object with \"name\" and stage overrides, got "
                        f"{type(v).__name__}")
    unknown = [k for k in v if k not in VARIANT_KEYS and not k.startswith("_")]
    if unknown:
      raise ConfigError(f"{at}: unknown key {unknown[0]!r} (a variant has: "
                        f"{', '.join(VARIANT_KEYS)})")
    name = v.get("name")
    if not isinstance(name, str) or not name.strip():
      raise ConfigError(f"{at}: needs a non-empty string \"name\"")
    at = f"{where}: variant {name!r}"
    slug = slugify(name)
    if slug in slugs:
      raise ConfigError(f"{at}: its directory name {slug!r} clashes with variant "
                        f"{slugs[slug]!r}; rename one")
    slugs[slug] = name
    group = v.get("group", "")
    if not isinstance(group, str):
      raise ConfigError(f"{at}: \"group\" must be a string (variants with the same group are "
                        f"repeats of one recipe), got {type(group).__name__}")
    row = {"name": name, "slug": slug, "note": str(v.get("note", "")), "group": group.strip()}
    for stage in STAGES:
      row[stage] = stage_overrides(stage, v.get(stage, {}), f"{at}: {stage}")
    out.append(row)
  return out


def select_variants(variants: list[dict[str, Any]], only: str, where: str) -> list[dict[str, Any]]:
  """The variants --only names (by name or dir name), in the preset's order; all if empty."""
  wanted = [w.strip() for w in only.split(",") if w.strip()]
  if not wanted:
    return variants
  known = {key: v["slug"] for v in variants for key in (v["name"], v["slug"])}
  unknown = [w for w in wanted if w not in known]
  if unknown:
    names = ", ".join(f"{v['name']!r} ({v['slug']})" for v in variants)
    raise ConfigError(f"--only {unknown[0]!r}: no such variant in {where} (variants: {names})")
  keep = {known[w] for w in wanted}
  return [v for v in variants if v["slug"] in keep]


def slugify(name: str) -> str:
  slug = re.sub(r"[^a-z0-9]+", "_", name.lower()).strip("_")
  return slug or "variant"


# ------------------------------------------------------------------ the stages' arguments


def _where(cfg: FindingsConfig) -> str:
  if cfg.preset:
    try:
      return str(find_preset(cfg.preset))
    except ConfigError:
      return f"--preset {cfg.preset}"
  return "FindingsConfig.variants"


def teacher_dir(cfg: FindingsConfig) -> str:
  return cfg.teacher or str(SHIPPED_TEACHER)


def demos_overrides(cfg: FindingsConfig, variant: Mapping[str, Any]) -> dict[str, Any]:
  """The variant's full demo settings: experiment fields < top-level ``demos`` < variant's."""
  base: dict[str, Any] = {"num_episodes": cfg.num_episodes,
                          "deterministic": cfg.deterministic_demos, "seed": cfg.demo_seed,
                          "gl_backend": cfg.gl_backend}
  if cfg.demo_steps is not None:
    base["num_steps"] = cfg.demo_steps
  if cfg.num_render_workers is not None:
    base["num_workers"] = cfg.num_render_workers
  if not cfg.progress:
    base["progress"] = False
  return {**base, **cfg.demos, **variant["demos"]}


def demos_key(cfg: FindingsConfig, demos: Mapping[str, Any]) -> tuple[str, str]:
  """(cache key, dir name) of a dataset: variants with equal keys share one dataset."""
  data = {k: v for k, v in demos.items() if k not in DEMOS_OPERATIONAL}
  data["teacher"] = str(Path(teacher_dir(cfg)).resolve())
  data["episodes_version"] = DEMO_EPISODES_VERSION
  key = json.dumps(data, sort_keys=True, default=str)
  mode = "det" if demos.get("deterministic") else "stoch"
  name = (f"n{demos.get('num_episodes')}_{mode}_seed{demos.get('seed')}_"
          f"{hashlib.sha1(key.encode()).hexdigest()[:8]}")
  return key, name


def demos_args(cfg: FindingsConfig, demos: Mapping[str, Any], out: Path) -> list[str]:
  return ["--teacher", teacher_dir(cfg), "--out", str(out)] + to_flags(
      demos, _stage_config("demos"), "demos")


def val_demos(cfg: FindingsConfig, out: Path) -> dict[str, Any] | None:
  """The shared held-out dataset (``--val-episodes``): its settings, dir and collect args."""
  if cfg.val_episodes <= 0:
    return None
  demos = {**demos_overrides(cfg, {"demos": {}}), "num_episodes": cfg.val_episodes,
           "seed": cfg.demo_seed + VAL_SEED_OFFSET, "deterministic": False}
  _, name = demos_key(cfg, demos)
  path = out / "demos" / f"val_{name}"
  return {"demos": demos, "dir": path, "args": demos_args(cfg, demos, path)}


def ft_overrides(cfg: FindingsConfig, variant: Mapping[str, Any]) -> dict[str, Any]:
  """The finetune fields a variant runs with: its own over the top-level ``ft`` over the
  experiment's."""
  return {"model": cfg.model, "num_steps": cfg.ft_steps, "batch_size": cfg.batch_size,
          "seed": cfg.seed, "num_envs": 0, **cfg.ft, **(variant.get("ft") or {})}


def ft_args(cfg: FindingsConfig, variant: Mapping[str, Any], dataset: Path, out: Path,
            val_dataset: Path | None = None) -> list[str]:
  merged = ft_overrides(cfg, variant)
  if val_dataset is not None:
    merged["val_dataset"] = str(val_dataset)
  return ["--preset", cfg.ft_preset, "--dataset", str(dataset), "--out", str(out)] + to_flags(
      merged, _stage_config("ft"), "ft")


def eval_args(cfg: FindingsConfig, variant: Mapping[str, Any], export: Path,
              out: Path) -> list[str]:
  merged: dict[str, Any] = {"max_steps": cfg.eval_max_steps, "gl_backend": cfg.gl_backend,
                            "name": variant["name"]}
  if cfg.num_render_workers is not None:
    merged["num_render_workers"] = cfg.num_render_workers
  if not cfg.progress:
    merged["progress"] = False
  merged.update({**cfg.eval, **variant["eval"]})
  return ["--policy", "octo", "--checkpoint", str(export), "--seeds", cfg.seeds,
          "--num-envs", str(cfg.num_envs), "--out", str(out)] + to_flags(
      merged, _stage_config("eval"), "eval")


def models_run(cfg: FindingsConfig, rows: Sequence[Mapping[str, Any]]) -> str:
  """The model presets the table's variants trained, since a variant may set its own."""
  ran = {r["variant"] for r in rows}
  models = [ft_overrides(cfg, v)["model"] for v in cfg.variants if v["name"] in ran]
  return " / ".join(dict.fromkeys(models)) or ft_overrides(cfg, {})["model"]


def plan(cfg: FindingsConfig) -> list[dict[str, Any]]:
  """Every stage's arguments for every variant, all checked before anything runs."""
  from train.eval import parse_seeds

  where = _where(cfg)
  checked = check_variants(cfg.variants, where,
                           {"demos": cfg.demos, "ft": cfg.ft, "eval": cfg.eval})
  variants = select_variants(checked, cfg.only, where)
  parse_seeds(cfg.seeds)
  if cfg.num_envs < 1:
    raise ConfigError(f"--num-envs must be >= 1 (got {cfg.num_envs})")
  if cfg.val_episodes < 0:
    raise ConfigError(f"--val-episodes must be >= 0 (got {cfg.val_episodes})")
  teacher = Path(teacher_dir(cfg))
  if not teacher.exists():
    raise ConfigError(f"--teacher {teacher}: no such directory (train.sac_brax writes one)")
  out = Path(cfg.out)
  val = val_demos(cfg, out)
  if val is not None:
    _parse("demos", val["args"], f"{where}: --val-episodes {cfg.val_episodes}: demos")
  trains_in = shared_finetunes(cfg, checked, out, val and val["dir"])
  steps = []
  for v in variants:
    demos = demos_overrides(cfg, v)
    key, name = demos_key(cfg, demos)
    data_dir = out / "demos" / name
    vdir = out / v["slug"]
    owner = trains_in[v["slug"]]
    ft_dir = out / owner["slug"] / "ft"
    step = {"variant": v, "demos_key": key, "demos_dir": data_dir,
            "demos_args": demos_args(cfg, demos, data_dir), "demos": demos,
            "ft_dir": ft_dir,
            "ft_args": ft_args(cfg, v, data_dir, ft_dir, val and val["dir"]),
            "ft_shared_with": None if owner is v else owner["name"],
            "val": val,
            "eval_dir": vdir / "eval",
            "eval_args": eval_args(cfg, v, ft_dir / "export", vdir / "eval")}
    # a dry parse: bad values fail now, not after hours of an earlier variant
    for stage in STAGES:
      _parse(stage, step[f"{stage}_args"], f"{where}: variant {v['name']!r}: {stage}")
    steps.append(step)
  return steps


def shared_finetunes(cfg: FindingsConfig, variants: Sequence[Mapping[str, Any]], out: Path,
                     val_dataset: Path | None) -> dict[str, Mapping[str, Any]]:
  """slug -> the variant whose finetune dir it trains in: the preset's first variant with the
  same demos and finetune arguments. Over the whole preset, not the ``--only`` selection, so a
  run is found again whichever variants a call selects (but moving or dropping that first
  variant moves the run). Grouped variants stand for separate training runs, since groups are
  compared as recipes on their runs: two of them sharing one run is an error."""
  first: dict[str, Mapping[str, Any]] = {}
  grouped: dict[str, Mapping[str, Any]] = {}  # finetune key -> the grouped variant that has it
  owner = {}
  for v in variants:
    _, name = demos_key(cfg, demos_overrides(cfg, v))
    key = json.dumps(ft_args(cfg, v, out / "demos" / name, Path("<run dir>"), val_dataset))
    owner[v["slug"]] = first.setdefault(key, v)
    if v["group"]:
      g = grouped.setdefault(key, v)
      if g is not v:
        raise ConfigError(
            f"{_where(cfg)}: variants {g['name']!r} (group {g['group']!r}) and {v['name']!r} "
            f"(group {v['group']!r}) would share one finetune, but grouped variants stand for "
            "separate training runs (recipes are compared on their runs): give them other ft "
            "settings (e.g. ft.seed) or leave \"group\" out")
  return owner


def _parse(stage: str, args: Sequence[str], where: str) -> Any:
  """Parse ``args`` with the stage's own CLI without running it; errors name ``where``."""
  import contextlib
  import io

  cls = _stage_config(stage)
  err = io.StringIO()
  try:
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
      parsed = cli(cls, list(args))
  except SystemExit:
    msg = " ".join(err.getvalue().split())[-600:]
    raise ConfigError(f"{where}: {shlex.join(args)} does not parse: {msg}") from None
  if hasattr(parsed, "validate"):
    parsed.validate()
  return parsed


# ------------------------------------------------------------------ running


def _stage_done(path: Path, args: Sequence[str], marker: str) -> bool:
  """True if ``path`` holds a finished stage run with exactly ``args``; error if other args."""
  rec = path / STAGE_FILE
  if not rec.exists():
    return False
  saved = json.loads(rec.read_text())
  if saved.get("args") != list(args):
    raise ConfigError(f"{path}: made by earlier arguments ({shlex.join(saved.get('args', []))}), "
                      f"not the current ones ({shlex.join(args)}); pass --fresh to start the "
                      f"experiment over, or use another --out")
  return (path / marker).exists()


def _mark_done(path: Path, args: Sequence[str]) -> None:
  write_json(path / STAGE_FILE, {"args": list(args), "date": _now()})


def _now() -> str:
  return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def _banner(text: str) -> float:
  print(f"\n=== [findings] {text} ===", flush=True)
  return time.perf_counter()


def final_loss(run_dir: Path, key: str = "loss") -> tuple[float | None, int | None]:
  """The last finite ``key`` (and its step) logged in ``run_dir/metrics.jsonl``."""
  p = run_dir / "metrics.jsonl"
  loss, step = None, None
  if p.exists():
    for line in p.read_text().splitlines():
      try:
        row = json.loads(line)
        value = float(row[key])
      except (ValueError, KeyError, TypeError):
        continue
      if math.isfinite(value):
        loss, step = value, int(row.get("step", 0))
  return loss, step


def dataset_facts(path: Path) -> dict[str, Any]:
  """Episodes, frames and demo mode from a dataset's meta.json."""
  meta = json.loads((path / "meta.json").read_text())
  prov = meta.get("provenance", {})
  rollout = meta.get("collection", {}).get("rollout", {})
  return {"episodes": int(meta["num_episodes"]), "frames": int(meta["num_frames"]),
          "mode": ("deterministic" if prov.get("deterministic") else "stochastic") + (
              f" + DART noise {prov['action_noise']:g}" if prov.get("action_noise") else ""),
          "rolled_out": rollout.get("num_episodes"), "teacher_success": rollout.get("success_rate")}


def run(cfg: FindingsConfig, argv: Sequence[str] | None = None) -> dict[str, Any]:
  """Run (or reuse) every stage of every variant; write and print the findings table."""
  steps = plan(cfg)
  out = Path(cfg.out)
  if cfg.fresh and out.exists():
    shutil.rmtree(out)
  for st in steps:  # a finished stage made with other arguments: fail before any work
    _stage_done(st["ft_dir"], st["ft_args"], "export")
    _stage_done(st["eval_dir"], st["eval_args"], "summary.json")
  out.mkdir(parents=True, exist_ok=True)
  write_json(out / "findings_config.json", to_dict(cfg))
  t_all = time.perf_counter()
  from train import collect_demos, octo_ft
  from train import eval as eval_cli

  made: dict[str, str] = {}  # demos key -> the variant that made or first found it
  val = steps[0]["val"]
  val_info = None
  if val is not None:
    if (val["dir"] / "meta.json").exists():
      print(f"[findings] held-out demos reused: {val['dir']}", flush=True)
    else:
      t0 = _banner(f"held-out demos for val_loss ({cfg.val_episodes} stochastic episodes, seed "
                   f"{val['demos']['seed']}: targets no variant trains on)")
      collect_demos.main(val["args"])
      print(f"[findings] held-out demos took {time.perf_counter() - t0:.0f}s", flush=True)
    val_info = {**dataset_facts(val["dir"]), "dir": str(val["dir"]), "settings": val["demos"]}
  rows = []
  for i, st in enumerate(steps):
    v = st["variant"]
    tag = f"{i + 1}/{len(steps)} {v['name']!r}"
    timings: dict[str, float] = {}
    data_dir, ft_dir, eval_dir = st["demos_dir"], st["ft_dir"], st["eval_dir"]

    # demos: one dataset per distinct setting, shared by the variants that ask for it
    reused = st["demos_key"] in made or (data_dir / "meta.json").exists()
    if reused:
      src = made.get(st["demos_key"], "an earlier run")
      print(f"[findings] {tag}: demos reused from {src}: {data_dir}", flush=True)
    else:
      t0 = _banner(f"{tag}: demos ({st['demos']['num_episodes']} episodes, "
                   f"{'deterministic' if st['demos']['deterministic'] else 'stochastic'})")
      collect_demos.main(st["demos_args"])
      timings["demos_s"] = time.perf_counter() - t0
    made.setdefault(st["demos_key"], v["name"])
    facts = dataset_facts(data_dir)

    # finetune: octo_ft resumes an interrupted run in the same dir by itself
    shared = st["ft_shared_with"]
    if _stage_done(ft_dir, st["ft_args"], "export"):
      how = f"shared with {shared!r}" if shared else "already done"
      print(f"[findings] {tag}: finetune {how}: {ft_dir}", flush=True)
    else:
      t0 = _banner(f"{tag}: finetune ({shlex.join(st['ft_args'][6:])})")
      res = octo_ft.main(st["ft_args"])
      if res.get("status") != "done":
        raise SystemExit(f"[findings] {tag}: finetune ended with status {res.get('status')!r} "
                         f"({res.get('error', 'see its log')}); rerun the same command to resume")
      _mark_done(ft_dir, st["ft_args"])
      timings["ft_s"] = time.perf_counter() - t0
    loss, loss_step = final_loss(ft_dir)
    val_loss, val_step = final_loss(ft_dir, "val_loss")
    if val_loss is not None and val_step != loss_step:
      print(f"[findings] {tag}: the last finite val_loss is from step {val_step}, the train loss "
            f"from step {loss_step}", flush=True)

    # closed-loop eval on the shared seeds
    if _stage_done(eval_dir, st["eval_args"], "summary.json"):
      print(f"[findings] {tag}: eval already done: {eval_dir}", flush=True)
    else:
      t0 = _banner(f"{tag}: eval on seeds {cfg.seeds} x {cfg.num_envs} envs")
      # --resume is operational, not a stage argument: seeds a cut-short call finished are kept
      eval_cli.main([*st["eval_args"], "--resume"])
      _mark_done(eval_dir, st["eval_args"])
      timings["eval_s"] = time.perf_counter() - t0
    summary = json.loads((eval_dir / "summary.json").read_text())
    rows.append({
        "variant": v["name"], "slug": v["slug"], "note": v["note"], "group": v["group"],
        "overrides": {
            s: v[s] for s in STAGES},
        "demos": {**facts, "dir": str(data_dir), "reused": reused, "settings": st["demos"]},
        "ft": {"dir": str(ft_dir), "shared_with": shared,
               "final_loss": loss, "final_loss_step": loss_step,
               "final_val_loss": val_loss, "final_val_loss_step": val_step,
               "args": st["ft_args"]},
        "eval": {"dir": str(eval_dir), "pooled": summary["pooled"], "per_seed": summary["per_seed"],
                 "seeds": summary["seeds"], "num_envs": summary["num_envs"],
                 "args": st["eval_args"]},
        "timings_s": timings})

  return report(cfg, rows, out, argv, time.perf_counter() - t_all, val_info)


# ------------------------------------------------------------------ report


def fmt_demos(d: Mapping[str, Any]) -> str:
  return f"{d['episodes']} ep, {d['frames']:,} frames, {d['mode']}"


def has_val(rows: Sequence[Mapping[str, Any]]) -> bool:
  return any(r["ft"].get("final_val_loss") is not None for r in rows)


def table_columns(rows: Sequence[Mapping[str, Any]]) -> list[str]:
  cols = list(TABLE_COLUMNS)
  if has_val(rows):
    cols.insert(cols.index("final train loss") + 1, VAL_COLUMN)
  return cols


def _fmt_loss(x: float | None) -> str:
  return "—" if x is None else f"{x:.4f}"


def fmt_row(row: Mapping[str, Any], with_val: bool = False) -> list[str]:
  from mjx_octo.evaluation.tables import fmt_success
  p = row["eval"]["pooled"]
  cells = [row["variant"], fmt_demos(row["demos"]), _fmt_loss(row["ft"]["final_loss"])]
  if with_val:
    cells.append(_fmt_loss(row["ft"].get("final_val_loss")))
  return cells + [f"{fmt_success(p)} ({p['successes']}/{p['episodes']})",
                  "—" if p.get("mean_steps") is None else f"{p['mean_steps']:.1f}"]


def findings_table(rows: Sequence[Mapping[str, Any]]) -> str:
  from mjx_octo.evaluation.tables import markdown_table
  with_val = has_val(rows)
  return markdown_table(table_columns(rows), [fmt_row(r, with_val) for r in rows])


def loss_vs_success_plot(rows: Sequence[Mapping[str, Any]], path: Path, title: str) -> Path | None:
  """Scatter of final train loss against pooled success (95% CI bars), one point per variant."""
  import matplotlib
  matplotlib.use("Agg")
  from matplotlib.figure import Figure

  panels = [("final_loss", "final train loss (last metrics.jsonl row)")]
  if has_val(rows):
    panels.append(("final_val_loss", "held-out loss (fixed windows of unseen demos)"))
  if not any(r["ft"].get(panels[0][0]) is not None for r in rows):
    return None
  fig = Figure(figsize=(6.0 * len(panels), 4.2), dpi=110, layout="constrained")
  for i, (key, label) in enumerate(panels):
    ax = fig.add_subplot(1, len(panels), i + 1)
    for r in rows:
      loss, p, name = r["ft"].get(key), r["eval"]["pooled"], r["variant"]
      if loss is None:
        continue
      y = 100 * p["rate"]
      err = [[y - 100 * p["ci_low"]], [100 * p["ci_high"] - y]]
      ax.errorbar([loss], [y], yerr=err, fmt="o", capsize=4, label=name)
      ax.annotate(name, (loss, y), textcoords="offset points", xytext=(6, 6), fontsize=8)
    ax.set_xlabel(label)
    ax.set_ylabel("closed-loop success, % (95% Wilson CI)")
    ax.set_ylim(-5, 105)
    ax.margins(x=0.3)  # room for the labels
    ax.grid(alpha=0.3)
  fig.suptitle(title or "loss vs success", fontsize=10)
  path.parent.mkdir(parents=True, exist_ok=True)
  tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
  fig.savefig(tmp, format="png")
  tmp.replace(path)
  return path


def loss_note(rows: Sequence[Mapping[str, Any]], key: str = "final_loss",
              label: str = "final train loss") -> str:
  """One line comparing the lowest-loss variant (by ``key``) with the most successful one."""
  have = [r for r in rows if r["ft"].get(key) is not None]
  if len(have) < 2:
    return ""
  low = min(have, key=lambda r: r["ft"][key])
  top = max(r["eval"]["pooled"]["rate"] for r in have)
  tied = [r for r in have if r["eval"]["pooled"]["rate"] == top]
  noun = label.split()[-2]  # "final train loss" -> "train", "held-out loss" -> "held-out"
  if len(tied) > 1:
    return (f"{len(tied)} variants tie on success ({100 * top:.1f}%) while their {label}es "
            f"differ (lowest: {low['variant']!r}, {low['ft'][key]:.4f}): the {noun} loss does "
            "not tell them apart any better than the eval does.")
  best = tied[0]
  if low is best:
    return (f"Lowest {label} and highest success: {low['variant']!r} (here the two agree; "
            "the loss is still no eval metric, read the success column).")
  return (f"Lowest {label}: {low['variant']!r} ({low['ft'][key]:.4f}, success "
          f"{100 * low['eval']['pooled']['rate']:.1f}%); highest success: {best['variant']!r} "
          f"({100 * best['eval']['pooled']['rate']:.1f}%, loss {best['ft'][key]:.4f}): "
          f"the {noun} loss does not rank the policies.")


def _ft_dir(row: Mapping[str, Any]) -> str | None:
  return (row.get("ft") or {}).get("dir")


def paired_notes(rows: list[dict[str, Any]]) -> str:
  """Each later variant against the first, episode by episode (the evals share their episodes),
  with the exact McNemar p; stored in the rows as ``paired_vs_first``."""
  from mjx_octo.evaluation.stats import p_equals, paired_counts
  from train.compare import CHECKPOINTS_NOT_RECIPES, load, pair

  if len(rows) < 2:
    return ""
  first = rows[0]
  try:
    pa, a, _ = load(first["eval"]["dir"])
  except SystemExit as e:
    return f"Not paired by episode ({e})."
  notes = []
  for r in rows[1:]:
    try:  # a note: never lose the finished run's report over it
      pb, b, _ = load(r["eval"]["dir"])
      ia, ib = pair(a, b, pa, pb)
    except SystemExit as e:
      notes.append(f"{r['variant']!r} not paired with {first['variant']!r} ({e})")
      continue
    c = paired_counts(a["success"][ia], b["success"][ib])
    r["paired_vs_first"] = {"against": first["variant"], **c.to_dict()}
    notes.append(f"{c.only_b} episodes succeed only with {r['variant']!r} and {c.only_a} only "
                 f"with {first['variant']!r} ({c.both} both, {c.neither} neither; exact "
                 f"McNemar {p_equals(c.p_value)})")
  paired = [r for r in rows[1:] if "paired_vs_first" in r]
  one_run = [r for r in paired if _ft_dir(first) is not None and _ft_dir(r) == _ft_dir(first)]
  caveat = []
  if one_run:
    one = len(one_run) == 1
    caveat.append(
        f"{', '.join(repr(r['variant']) for r in one_run)} share{'s' if one else ''} the "
        f"finetune of {first['variant']!r}, so {'its' if one else 'their'} p tests the eval "
        "settings on that one checkpoint; another training run may answer otherwise.")
  if len(one_run) < len(paired):
    caveat.append(CHECKPOINTS_NOT_RECIPES)
  return "Paired by episode: " + "; ".join(notes) + "." + "".join(" " + c for c in caveat)


def repeat_groups(rows: Sequence[Mapping[str, Any]]) -> dict[str, list[Mapping[str, Any]]]:
  """The rows of each ``group`` with two or more runs (a recipe's repeats), in row order."""
  groups: dict[str, list[Mapping[str, Any]]] = {}
  for r in rows:
    if r.get("group"):
      groups.setdefault(r["group"], []).append(r)
  return {name: runs for name, runs in groups.items() if len(runs) >= 2}


def spread_notes(rows: list[dict[str, Any]]) -> str:
  """For each group of repeats (variants sharing a ``group``: one recipe, other training seeds),
  their success on the episodes all of them ran, and whether the runs differ by more than their
  shared episodes' noise: Cochran's Q, or for two runs the exact McNemar test. Stored in the
  rows as ``spread``."""
  from mjx_octo.evaluation.stats import (cochran_q, mcnemar_exact, p_equals, paired_counts,
                                         rate_spread)
  from train.compare import load, shared_successes

  notes = []
  for name, runs in repeat_groups(rows).items():
    try:  # a note: never lose the finished run's report over it
      _, x = shared_successes([load(r["eval"]["dir"]) for r in runs], common_only=True)
    except SystemExit as e:
      notes.append(f"group {name!r}: not compared ({e})")
      continue
    if not len(x):
      notes.append(f"group {name!r}: not compared (its runs share no episode)")
      continue
    q, p = cochran_q(x)
    if len(runs) == 2:  # small counts: the exact test, as train.compare A B gives
      pc = paired_counts(x[:, 0], x[:, 1])
      p = mcnemar_exact(pc.only_a, pc.only_b)
    rates, sd, noise = rate_spread(x)
    spread = {"runs": [r["variant"] for r in runs], "episodes": len(x),
              "rates": rates.tolist(), "mean": float(rates.mean()), "sd": sd,
              "binomial_sd": noise, "cochran_q": q, "p_value": p,
              "test": "exact McNemar" if len(runs) == 2 else "Cochran's Q"}
    for r in runs:
      r["spread"] = {"group": name, **spread}
    each = ", ".join(f"{100 * rt:.1f}%" for rt in rates)
    notes.append(f"{name!r}, {len(runs)} runs: {each} on the {len(x)} episodes all ran "
                 f"(mean {100 * rates.mean():.1f}%, sd {100 * sd:.1f} points between runs, "
                 f"against {100 * noise:.1f} points of one run's eval noise; "
                 + (f"exact McNemar {p_equals(p)})" if len(runs) == 2 else
                    f"Cochran's Q = {q:.2f}, {p_equals(p)})"))
  return ("Repeats of one recipe: " + "; ".join(notes) + ".") if notes else ""


def recipe_notes(rows: list[dict[str, Any]]) -> tuple[str, list[dict[str, Any]] | None]:
  """With two or more groups of two or more runs, each later group's mean success against the
  first's on the episodes all their runs ran, with Welch's t-test on the runs' rates (as
  ``train.compare --recipes``): the note, and the rows for findings.json (None if no test)."""
  from train.compare import load, recipe_comparison, recipe_groups, shared_successes

  repeats = repeat_groups(rows)
  if len(repeats) < 2:
    return "", None
  runs = [r for group in repeats.values() for r in group]
  try:  # a note: never lose the finished run's report over it
    _, x = shared_successes([load(r["eval"]["dir"]) for r in runs], common_only=True)
  except SystemExit as e:
    return f"Recipes not compared ({e}).", None
  if not len(x):
    return "Recipes not compared (their runs share no episode).", None
  groups = recipe_groups(len(runs), [r["group"] for r in runs], "train.findings")
  recipes, table, verdict = recipe_comparison([r["variant"] for r in runs], groups, x.mean(axis=0))
  return f"Recipes, on the {len(x)} episodes all their runs ran:\n\n{table}\n\n{verdict}", recipes


def loss_notes(rows: Sequence[Mapping[str, Any]]) -> str:
  """The train-loss line, then the held-out-loss line when the finetunes logged one; variants
  that share a finetune count once (by their most successful eval), since their losses are
  one run's."""
  runs: dict[Any, Mapping[str, Any]] = {}
  for i, r in enumerate(rows):
    key = _ft_dir(r) or i
    if key not in runs or r["eval"]["pooled"]["rate"] > runs[key]["eval"]["pooled"]["rate"]:
      runs[key] = r
  runs = list(runs.values())
  notes = [loss_note(runs)]
  if has_val(runs):
    notes.append(loss_note(runs, "final_val_loss", "held-out loss"))
  return " ".join(n for n in notes if n)


def _device() -> dict[str, Any]:
  import jax
  d = jax.devices()[0]
  return {"platform": d.platform, "device_kind": getattr(d, "device_kind", ""),
          "count": jax.device_count(), "jax": jax.__version__}


def report(cfg: FindingsConfig, rows: list[dict[str, Any]], out: Path,
           argv: Sequence[str] | None, wall_s: float,
           val: Mapping[str, Any] | None = None) -> dict[str, Any]:
  table = findings_table(rows)
  png = loss_vs_success_plot(rows, out / "loss_vs_success.png", cfg.title)
  argv = list(argv if argv is not None else sys.argv[1:])
  command = "python -m train.findings " + shlex.join(argv)
  note = loss_notes(rows)
  paired = paired_notes(rows)
  spread = spread_notes(rows)
  recipes_note, recipes = recipe_notes(rows)
  recipes_png = None
  if recipes:
    from mjx_octo.evaluation.plots import recipe_runs
    recipes_png = recipe_runs(recipes, out / "recipes.png", cfg.title or "Success per run, by recipe")
  eps = rows[0]["eval"]
  scale = (f"{len(eps['seeds'])} seed(s) ({', '.join(map(str, eps['seeds']))}) x {eps['num_envs']} "
           f"episodes per variant, identical episodes for every variant; success pooled over seeds "
           f"with a 95% Wilson CI; mean steps over successes; final train loss = the last "
           f"`loss` in the finetune run's metrics.jsonl ({models_run(cfg, rows)}, {cfg.ft_preset}, "
           f"{cfg.ft_steps} steps, batch {cfg.batch_size}).")
  if cfg.only and len(rows) < len(cfg.variants):
    scale += (f" Run with --only {cfg.only}: the preset's other variants are not in this "
              f"table.")
  if val is not None and has_val(rows):
    scale += (f" Held-out loss = the last `val_loss`: the Octo loss on fixed windows of "
              f"{val['episodes']} fresh teacher episodes ({val['frames']:,} frames, seed "
              f"{val['settings']['seed']}) that no variant trains on.")
  device = _device()
  date = _now()
  md = [f"# {cfg.title or 'Finding: ' + (cfg.preset or 'variants')}", ""]
  if cfg.expectation:
    md += [f"Expected: {cfg.expectation}", ""]
  md += [table, "", scale, ""]
  if paired:
    md += [paired, ""]
  if spread:
    md += [spread, ""]
  if recipes_note:
    md += [recipes_note, ""]
  if recipes_png is not None:
    md += [f"![runs by recipe]({recipes_png.name})", ""]
  if note:
    md += [note, ""]
  if png is not None:
    md += [f"![loss vs success]({png.name})", ""]
  md += ["```bash", command, "```", "",
         f"Device: {device['platform']} {device['device_kind']} x{device['count']} "
         f"(JAX {device['jax']}); date {date}; wall {wall_s / 60:.1f} min.", ""]
  write_text_atomic(out / "FINDINGS.md", "\n".join(md))
  doc = {"title": cfg.title, "expectation": cfg.expectation, "preset": cfg.preset,
         "command": command, "table": table, "columns": table_columns(rows), "rows": rows,
         "val_demos": val,
         "loss_note": note, "paired_note": paired, "spread_note": spread,
         "recipes_note": recipes_note, "recipes": recipes,
         "recipes_plot": recipes_png.name if recipes_png else None,
         "plot": png.name if png else None, "config": to_dict(cfg),
         "teacher": teacher_dir(cfg), "device": device, "date": date, "wall_s": wall_s}
  write_json(out / "findings.json", doc)
  plots_written = "".join(f", {p.name}" for p in (png, recipes_png) if p is not None)
  print(f"\n[findings] wrote {out}/: FINDINGS.md, findings.json{plots_written}; per variant: "
        "<variant>/ft (or the run it shares), <variant>/eval; demos/")
  print(f"\n{cfg.title or 'Findings'}: {scale}\n")
  if paired:
    print(paired + "\n")
  if spread:
    print(spread + "\n")
  if recipes_note:
    print(recipes_note + "\n")
  if note:
    print(note + "\n")
  print(table, flush=True)
  return doc


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
  argv = list(sys.argv[1:] if argv is None else argv)
  try:
    return run(cli(FindingsConfig, argv, description=__doc__), argv)
  except ConfigError as e:
    raise SystemExit(f"train.findings: {e}") from e


if __name__ == "__main__":
  main()
