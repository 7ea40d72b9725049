"""Typed dataclass configs with named presets in ``configs/`` and a tyro CLI.

A preset is a JSON file of field overrides (nested dicts for nested dataclasses).
``--preset NAME`` loads ``configs/NAME.json`` (or a path) as the defaults, and any
other flag on the command line overrides a field of the result.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
from pathlib import Path
from typing import Any, Callable, Sequence, TypeVar

T = TypeVar("T")

PROJECT_ROOT = Path(__file__).resolve().parents[1]
CONFIG_DIRS = (PROJECT_ROOT / "configs", Path.cwd() / "configs")


class ConfigError(ValueError):
  """A preset or flag that does not fit the config's fields."""


def find_preset(name: str) -> Path:
  """Resolve a preset name (``sac_cpu``) or path (``my.json``) to a file."""
  path = Path(name)
  if path.suffix == ".json" and path.exists():
    return path
  for d in CONFIG_DIRS:
    cand = d / f"{name}.json"
    if cand.exists():
      return cand
  available = sorted({p.stem for d in CONFIG_DIRS if d.is_dir() for p in d.glob("*.json")})
  raise ConfigError(f"--preset {name!r}: no file {name}.json in {CONFIG_DIRS[0]} "
                    f"(available: {', '.join(available) or 'none'})")


def apply_overrides(cfg: T, overrides: dict[str, Any], where: str) -> T:
  """Return ``cfg`` with ``overrides`` applied; unknown keys are an error naming ``where``."""
  fields = {f.name: f for f in dataclasses.fields(cfg)}
  changes = {}
  for key, value in overrides.items():
    if key.startswith("_"):  # comments such as "_doc"
      continue
    if key not in fields:
      raise ConfigError(f"{where}: unknown key {key!r} for {type(cfg).__name__} "
                        f"(fields: {', '.join(fields)})")
    current = getattr(cfg, key)
    if dataclasses.is_dataclass(current) and isinstance(value, dict):
      value = apply_overrides(current, value, f"{where}.{key}")
    elif isinstance(current, tuple) and isinstance(value, list):
      value = tuple(value)
    changes[key] = value
  return dataclasses.replace(cfg, **changes)


def load_preset(cls: type[T], name: str, base: T | None = None) -> T:
  path = find_preset(name)
  try:
    overrides = json.loads(path.read_text())
  except json.JSONDecodeError as e:
    raise ConfigError(f"{path}: not valid JSON ({e})") from e
  if not isinstance(overrides, dict):
    raise ConfigError(f"{path}: a preset must be a JSON object of field overrides")
  cfg = base if base is not None else cls()
  if "preset" in {f.name for f in dataclasses.fields(cfg)}:
    overrides = {**overrides, "preset": name}
  return apply_overrides(cfg, overrides, str(path))


def _split_preset(argv: Sequence[str]) -> tuple[str | None, list[str]]:
  preset, rest, it = None, [], iter(argv)
  for arg in it:
    if arg == "--preset":
      preset = next(it, None)
      if preset is None:
        raise ConfigError("--preset needs a name")
    elif arg.startswith("--preset="):
      preset = arg.split("=", 1)[1]
    else:
      rest.append(arg)
  return preset, rest


def cli(cls: type[T], argv: Sequence[str] | None = None, description: str | None = None,
        default: T | None = None) -> T:
  """Parse ``argv`` into ``cls``: preset first, then flags (``--num-envs 8``)."""
  import tyro

  argv = list(sys.argv[1:] if argv is None else argv)
  preset, rest = _split_preset(argv)
  cfg = default if default is not None else cls()
  if preset:
    cfg = load_preset(cls, preset, cfg)
  return tyro.cli(cls, args=rest, default=cfg, description=description or cls.__doc__)


def to_dict(cfg: Any) -> dict[str, Any]:
  return dataclasses.asdict(cfg)


def write_atomic(path: str | os.PathLike, write: Callable[[Path], Any]) -> Path:
  """``write(tmp)`` to a temp file beside ``path``, then rename, so a reader (or a run cut short
  mid-write) never sees half a file; a failed write leaves neither file nor temp behind. The temp
  keeps the suffix, for writers that go by it."""
  import uuid

  path = Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}{path.suffix}")
  try:
    write(tmp)
    os.replace(tmp, path)
  except BaseException:
    tmp.unlink(missing_ok=True)
    raise
  return path


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
  write_atomic(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def write_json(path: str | os.PathLike, obj: Any) -> None:
  write_text_atomic(path, json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n")
