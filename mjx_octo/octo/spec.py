"""ModuleSpec dicts (``{"module", "name", "args", "kwargs"}``) as the official configs write them.

Specs name official classes (``octo.model.components.tokenizers:ImageTokenizer``); we map each to
our implementation by class name, accepting the official module path or ours. Anything else is an
error that names the spec, so a config we cannot honour fails at build time, not halfway through.
Specs we write use the official paths, so the official code can read our configs.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, Mapping, Optional

SPEC_KEYS = {"module", "name", "args", "kwargs"}

# official module path -> class names we implement
OFFICIAL: dict[str, tuple[str, ...]] = {
    "octo.model.components.tokenizers": (
        "ImageTokenizer", "LanguageTokenizer", "LowdimObsTokenizer", "BinTokenizer"),
    "octo.model.components.vit_encoders": (
        "SmallStem", "SmallStem16", "SmallStem32", "PatchEncoder"),
    "octo.model.components.action_heads": (
        "DiffusionActionHead", "ContinuousActionHead", "MSEActionHead", "L1ActionHead"),
    "octo.data.utils.text_processing": ("HFTokenizer",),  # built by octo_model.make_text_processor
}


def _ours(name: str) -> Any:
  from mjx_octo.octo.components import action_heads, tokenizers, vit_encoders
  for mod in (tokenizers, vit_encoders, action_heads):
    if hasattr(mod, name):
      return getattr(mod, name)
  raise KeyError(name)


def official_path(name: str) -> str:
  for module, names in OFFICIAL.items():
    if name in names:
      return module
  raise KeyError(name)


def is_spec(obj: Any) -> bool:
  return isinstance(obj, Mapping) and set(obj.keys()) == SPEC_KEYS


class UnknownModuleError(ValueError):
  """A config names a module mjx_octo does not implement."""


def check_known(spec: Mapping[str, Any], where: str = "config") -> None:
  """UnknownModuleError naming the spec (and what is supported) unless we implement it."""
  if not is_spec(spec):
    raise ValueError(f"{where}: expected a ModuleSpec dict with keys {sorted(SPEC_KEYS)}, "
                     f"got {spec!r}")
  module, name = spec["module"], spec["name"]
  known = module in OFFICIAL and name in OFFICIAL[module]
  ours = module.startswith("mjx_octo.") and name in {n for v in OFFICIAL.values() for n in v}
  if not (known or ours):
    supported = ", ".join(f"{m}:{n}" for m, ns in OFFICIAL.items() for n in ns)
    raise UnknownModuleError(f"{where}: unknown module {module}:{name}. mjx_octo supports: "
                             f"{supported}")


def resolve(spec: Mapping[str, Any], where: str = "config") -> Any:
  """The class a (model-part) spec names."""
  check_known(spec, where)
  return _ours(spec["name"])


def _tuplify(x: Any) -> Any:
  """JSON lists -> tuples (hashable module fields); nested specs stay dicts."""
  if isinstance(x, list):
    return tuple(_tuplify(v) for v in x)
  if isinstance(x, Mapping) and not is_spec(x):
    return {k: _tuplify(v) for k, v in x.items()}
  return x


def instantiate(spec: Mapping[str, Any], where: str = "config",
                extra: Optional[Mapping[str, Any]] = None) -> tuple[Callable[..., Any], str]:
  """(constructor with the spec's args, class name). ``extra`` kwargs apply only where the class
  has such a field (e.g. ``dtype``), so runtime options never leak into the official config."""
  cls = resolve(spec, where)
  kwargs = {k: _tuplify(v) for k, v in dict(spec["kwargs"]).items()}
  fields = {f.name for f in dataclasses.fields(cls)} if dataclasses.is_dataclass(cls) else None
  if fields is not None:
    unknown = sorted(set(kwargs) - fields)
    if unknown:
      raise ValueError(f"{where}: {spec['name']} has no argument(s) {unknown}")
    for k, v in (extra or {}).items():
      if k in fields and k not in kwargs:
        kwargs[k] = v
  args = tuple(_tuplify(a) for a in spec.get("args", ()))
  return functools.partial(cls, *args, **kwargs), spec["name"]


def create(name: str, *args: Any, **kwargs: Any) -> dict[str, Any]:
  """A spec for one of our classes, under its official module path."""
  return {"module": official_path(name), "name": name, "args": list(args), "kwargs": kwargs}
