"""Policies for closed-loop eval (the Policy protocol of docs/CONTRACTS.md) and their registry.

Built in: ``random`` and ``teacher`` (the SAC teacher, deterministic or stochastic). Octo
policies live downstream (the finetune stage) and join through a loader hook, so this package
never imports them at module import::

  register_policy_loader("octo", load_octo_policy)   # in mjx_octo/finetune/policy.py

``build_policy("octo", ckpt)`` imports the default module of a name it does not know yet
(``LAZY_LOADERS``) and expects it to register itself or to define the named function.
"""

from __future__ import annotations

import importlib
import re
from pathlib import Path
from typing import Any, Callable, Protocol, runtime_checkable

import jax
import jax.numpy as jnp

ACTION_DIM = 7


@runtime_checkable
class Policy(Protocol):
  name: str
  needs_images: bool

  def init_carry(self, num_envs: int) -> Any: ...

  def act(self, carry: Any, obs: dict, key: jax.Array) -> tuple[Any, jax.Array]: ...


# loader(checkpoint, **options) -> Policy. Options the eval CLI passes: deterministic (bool),
# actions_per_chunk (int), sampler (str), num_samples (int), ensemble (float | None: the
# temporal ensemble's exp weight, None = off), seed (int). A loader takes **_ so
# new options never break it.
PolicyLoader = Callable[..., Policy]

LAZY_LOADERS: dict[str, str] = {
    "octo": "mjx_octo.finetune.policy:load_octo_policy",
    "octo-zero-shot": "mjx_octo.finetune.policy:load_octo_zero_shot_policy",
}
_LOADERS: dict[str, PolicyLoader] = {}


def register_policy_loader(name: str, loader: PolicyLoader) -> None:
  """Make ``--policy NAME`` build policies with ``loader(checkpoint, **options)``."""
  if not callable(loader):
    raise TypeError(f"register_policy_loader({name!r}): loader must be callable")
  _LOADERS[name] = loader


def register_lazy_loader(name: str, target: str) -> None:
  """Point ``name`` at ``"module.path:function"``, imported only when first built."""
  if ":" not in target:
    raise ValueError(f"register_lazy_loader({name!r}): target must be 'module:function', got {target!r}")
  LAZY_LOADERS[name] = target


def available_policies() -> list[str]:
  return sorted(set(_LOADERS) | set(LAZY_LOADERS))


def _resolve(name: str) -> PolicyLoader:
  if name in _LOADERS:
    return _LOADERS[name]
  if name not in LAZY_LOADERS:
    raise KeyError(f"--policy {name!r}: unknown (known: {', '.join(available_policies())}); "
                   "register one with mjx_octo.evaluation.policies.register_policy_loader")
  module, attr = LAZY_LOADERS[name].split(":", 1)
  try:
    mod = importlib.import_module(module)
  except ImportError as e:
    raise ImportError(f"--policy {name!r} needs module {module} (its loader hook); importing it "
                      f"failed: {e}") from e
  if name in _LOADERS:  # the module registered itself on import
    return _LOADERS[name]
  fn = getattr(mod, attr, None)
  if fn is None:
    raise ImportError(f"--policy {name!r}: {module} neither called register_policy_loader({name!r}, ...) "
                      f"nor defines {attr}(checkpoint, **options)")
  _LOADERS[name] = fn
  return fn


def build_policy(name: str, checkpoint: str | Path | None = None, **options: Any) -> Policy:
  """Build a registered policy and check it against the Policy protocol."""
  policy = _resolve(name)(None if checkpoint is None else str(checkpoint), **options)
  check_policy(policy, where=f"--policy {name}")
  return policy


def check_policy(policy: Any, where: str = "policy") -> None:
  """Fail early, naming the missing piece, when ``policy`` does not follow the protocol."""
  missing = [a for a in ("name", "needs_images", "init_carry", "act") if not hasattr(policy, a)]
  if missing:
    raise TypeError(f"{where}: {type(policy).__name__} lacks {missing} of the Policy protocol "
                    "(docs/CONTRACTS.md)")


# lister(run_dir) -> [{"step": int, "checkpoint": str, "loss": float?}, ...] for --training-curve.
CheckpointLister = Callable[[str], list[dict[str, Any]]]
_LISTERS: dict[str, CheckpointLister] = {}
_STEP_DIR = re.compile(r"^(?:checkpoint|ckpt|step)?[_-]?(\d+)$")


def register_checkpoint_lister(name: str, lister: CheckpointLister) -> None:
  """How ``--policy NAME --training-curve`` finds a run's checkpoints (default: step dirs)."""
  _LISTERS[name] = lister


def list_checkpoints(name: str, run_dir: str | Path) -> list[dict[str, Any]]:
  """A run's checkpoints sorted by step; a registered lister wins over the generic search.

  The generic search takes sub-directories named ``<step>``, ``checkpoint_<step>``,
  ``ckpt_<step>`` or ``step_<step>`` in ``run_dir`` or ``run_dir/checkpoints``.
  """
  run_dir = Path(run_dir)
  if not run_dir.is_dir():
    raise FileNotFoundError(f"--checkpoint {run_dir}: not a directory (--training-curve needs a run dir)")
  try:
    _resolve(name)  # importing a lazy module may register its lister
  except (ImportError, KeyError):
    pass
  if name in _LISTERS:
    found = list(_LISTERS[name](str(run_dir)))
  else:
    found = []
    for base in (run_dir, run_dir / "checkpoints"):
      if base.is_dir():
        for d in base.iterdir():
          m = _STEP_DIR.match(d.name)
          if d.is_dir() and m:
            found.append({"step": int(m.group(1)), "checkpoint": str(d)})
  if not found:
    raise FileNotFoundError(f"--checkpoint {run_dir}: no checkpoints found (step-numbered "
                            "sub-directories, or a lister registered with register_checkpoint_lister)")
  return sorted(found, key=lambda c: c["step"])


def policy_info(policy: Any) -> dict[str, Any]:
  """Optional table metadata: ``policy.info`` may give params, input, training."""
  info = dict(getattr(policy, "info", None) or {})
  info.setdefault("input", "overhead+wrist" if getattr(policy, "needs_images", False) else "state")
  info.setdefault("params", None)
  info.setdefault("training", "")
  return info


@jax.tree_util.register_pytree_node_class
class RandomPolicy:
  """Uniform actions in [-1, 1]: the floor every learned policy must beat.

  An empty pytree, so every instance shares one compiled episode.
  """
  needs_images = False

  def __init__(self, name: str = "random"):
    self.name = name
    self.info = {"params": 0, "input": "state", "training": "none"}

  def tree_flatten(self):
    return (), None

  @classmethod
  def tree_unflatten(cls, aux, children):
    return cls()

  def init_carry(self, num_envs: int) -> Any:
    return ()

  def act(self, carry: Any, obs: dict, key: jax.Array) -> tuple[Any, jax.Array]:
    n = obs["state"].shape[0]
    return carry, jax.random.uniform(key, (n, ACTION_DIM), jnp.float32, -1.0, 1.0)


@jax.tree_util.register_pytree_node_class
class TeacherPolicy:
  """The SAC teacher on state observations; ``deterministic`` takes the mean action.

  A pytree (the teacher's arrays and the ``deterministic`` flag are its leaves), so the
  runner passes it into ``jax.jit`` as an argument: every teacher checkpoint of one network
  shape, deterministic or stochastic, shares one compile.
  """
  needs_images = False

  def __init__(self, teacher: Any, deterministic: bool = True, name: str | None = None,
               info: dict | None = None):
    if not hasattr(teacher, "act"):
      raise TypeError(f"TeacherPolicy: {type(teacher).__name__} has no act(obs, key, deterministic)")
    self.teacher = teacher
    self.deterministic = bool(deterministic)
    self.name = name or ("teacher-det" if self.deterministic else "teacher-stoch")
    self.info = info

  @property
  def info(self) -> dict:
    return {"params": _count_params(self.teacher), "input": "state",
            "training": "SAC (brax)", **(self._info or {})}

  @info.setter
  def info(self, value: dict | None) -> None:
    self._info = dict(value or {})

  def tree_flatten(self):
    # Name and info stay out of the treedef (the jit cache key); traced code never reads them.
    return (self.teacher, jnp.asarray(self.deterministic)), None

  @classmethod
  def tree_unflatten(cls, aux, children):
    obj = object.__new__(cls)
    obj.teacher, obj.deterministic = children
    obj.name, obj._info = "teacher", {}
    return obj

  def init_carry(self, num_envs: int) -> Any:
    return ()

  def act(self, carry: Any, obs: dict, key: jax.Array) -> tuple[Any, jax.Array]:
    return carry, self.teacher.act(obs["state"], key, self.deterministic)


def _count_params(obj: Any) -> int | None:
  params = getattr(obj, "params", None)
  if params is None:
    return None
  try:
    leaves = jax.tree_util.tree_leaves(params)
    return int(sum(int(getattr(x, "size", 0)) for x in leaves)) or None
  except Exception:  # noqa: BLE001 - metadata only, never worth failing an eval over
    return None


def load_teacher(checkpoint: str | Path | None) -> Any:
  """Load a ``Teacher`` saved by ``python -m train.sac_brax`` (a teacher dir or its run dir)."""
  if checkpoint is None:
    raise ValueError("--policy teacher needs --checkpoint DIR (a dir written by train.sac_brax)")
  from mjx_octo.teacher.policy import load_teacher as _load
  return _load(checkpoint)


def _teacher_loader(checkpoint: str | None, deterministic: bool = True, **_: Any) -> Policy:
  return TeacherPolicy(load_teacher(checkpoint), deterministic=deterministic,
                       info={"checkpoint": str(checkpoint)})


def _random_loader(checkpoint: str | None = None, **_: Any) -> Policy:
  return RandomPolicy()


register_policy_loader("random", _random_loader)
register_policy_loader("teacher", _teacher_loader)
