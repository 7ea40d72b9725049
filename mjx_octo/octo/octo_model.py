"""OctoModel: the user-facing bundle of module, params, config, example batch and statistics.

Mirrors the official API (``load_pretrained``, ``save_pretrained``, ``from_config``,
``create_tasks``, ``sample_actions``, ``run_transformer``) so Octo users need learn nothing new.
Jitted programs take only params and inputs (not the example batch or statistics) and are cached
per model lineage, so ``model.replace(params=...)`` reuses the compiled sampler.
"""

from __future__ import annotations

import enum
import logging
import os
import time
from functools import partial
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import flax.traverse_util as tu
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mjx_octo.compat import env_switched_off
from mjx_octo.compilation import gemm_compiler_options, sample_gemm, threefry_gpu_kernel
from mjx_octo.octo import checkpoint as ckpt
from mjx_octo.octo import hf_config
from mjx_octo.octo.components.tokenizers import LanguageTokenizer, is_precomputed_language
from mjx_octo.octo.octo_module import OctoModule
from mjx_octo.octo.spec import UnknownModuleError, check_known, is_spec

log = logging.getLogger(__name__)
# "0" (or false/no/off) compiles a GPU init with JAX's default threefry lowering (side by side)
INIT_RNG_KERNEL_ENV = "MJX_OCTO_INIT_RNG_KERNEL"
_kernel_works: dict[str, bool] = {}  # backend -> whether a probe draw compiled and ran
Data = Mapping[str, Any]


class NormalizationType(str, enum.Enum):
  NORMAL = "normal"
  BOUNDS = "bounds"


def param_count(params: Data, exclude: str | None = "hf_model") -> int:
  """Number of scalars, leaving out any subtree whose path contains ``exclude``."""
  flat = tu.flatten_dict(dict(params))
  return int(sum(np.prod(np.shape(v)) for k, v in flat.items()
                 if exclude is None or exclude not in k))


def _verify_shapes(tree: Data, name: str, example: Data, starting_dim: int) -> None:
  """Shapes past the batch (and window) dims must match the example batch; names the key."""
  flat, ex = tu.flatten_dict(dict(tree)), tu.flatten_dict(dict(example))
  bad = {"/".join(k): f"{np.shape(flat[k])} vs example {np.shape(ex[k])}" for k in flat
         if k in ex and np.shape(flat[k])[starting_dim:] != np.shape(ex[k])[starting_dim:]}
  if bad:
    raise ValueError(f"{name} does not match the model's example batch: {bad}")
  missing = {"/".join(k) for k in ex} - {"/".join(k) for k in flat}
  if missing:
    log.debug("%s lacks example-batch keys %s", name, sorted(missing))


def _language_tokenizers(module: OctoModule) -> dict[str, LanguageTokenizer]:
  toks = module.octo_transformer.task_tokenizers
  return {k: t for k, t in toks.items() if isinstance(t, LanguageTokenizer) and t.encoder}


def _lang_encoders(model_config: Data) -> dict[str, str]:
  """{tokenizer name: encoder string} for LanguageTokenizers that run an HF encoder."""
  out = {}
  for k, spec in dict(model_config.get("task_tokenizers", {})).items():
    if is_spec(spec) and spec["name"] == "LanguageTokenizer" and spec["kwargs"].get("encoder"):
      out[k] = spec["kwargs"]["encoder"]
  return out


def make_text_processor(config: Data, search_dirs: Sequence[str | os.PathLike] = (),
                        t5_configs: Optional[Mapping[str, Any]] = None) -> Any:
  """The config's ``text_processor`` spec, built offline.

  An ``HFTokenizer`` spec uses a local T5 ``spiece.model`` when one is found (in ``search_dirs``,
  ``<dir>/<tokenizer_name>/``, ``$MJX_OCTO_SPIECE_MODEL`` or the HF cache) and otherwise the
  word-hash fallback of ``components.text_processing``; the choice is logged.
  """
  from mjx_octo.octo.components import text_processing as tp

  spec = config.get("text_processor")
  if spec is None:
    log.info("text_processor: null (token ids or embeddings are fed directly)")
    return None
  check_known(spec, "config.text_processor")  # UnknownModuleError naming it
  if spec["name"] != "HFTokenizer":
    raise UnknownModuleError(f"config.text_processor: {spec['module']}:{spec['name']} is not a "
                             "text processor (only HFTokenizer)")
  kwargs = dict(spec["kwargs"])
  if kwargs.get("encode_with_model"):
    raise ValueError("config.text_processor: HFTokenizer(encode_with_model=True) is not supported")
  name = kwargs.get("tokenizer_name", "t5-base")
  max_length = int(dict(kwargs.get("tokenizer_kwargs") or {}).get("max_length", 64))
  encoders = list((t5_configs or {}).values())
  vocab = int(getattr(encoders[0], "vocab_size", tp.T5_BASE_VOCAB_SIZE)) if encoders \
      else tp.T5_BASE_VOCAB_SIZE
  for d in search_dirs:
    for cand in (Path(d) / "spiece.model", Path(d) / name / "spiece.model"):
      if cand.is_file():
        proc = tp.make_text_processor(cand, vocab_size=vocab, max_length=max_length)
        log.info("text_processor: %s", proc.describe())
        return proc
  proc = tp.make_text_processor(spec, vocab_size=vocab, max_length=max_length)
  log.info("text_processor: %s", proc.describe())
  return proc


def _stats_arrays(stats: Optional[Data]) -> Optional[dict[str, np.ndarray]]:
  if stats is None:
    return None
  out = {k: np.asarray(stats[k], np.float32) for k in ("mean", "std", "p01", "p99") if k in stats}
  if "mask" in stats:
    out["mask"] = np.asarray(stats["mask"], bool)
  return out


def _unnormalize(action: jax.Array, stats: Data, kind: NormalizationType) -> jax.Array:
  if kind == NormalizationType.NORMAL:
    mask = stats.get("mask", jnp.ones_like(stats["mean"], dtype=bool))
    action = action[..., :mask.shape[-1]]
    return jnp.where(mask, action * stats["std"] + stats["mean"], action)
  if kind == NormalizationType.BOUNDS:
    mask = stats.get("mask", jnp.ones_like(stats["p01"], dtype=bool))
    action = action[..., :mask.shape[-1]]
    return jnp.where(mask, (action + 1) * (stats["p99"] - stats["p01"]) / 2 + stats["p01"], action)
  raise ValueError(f"normalization_type {kind!r}: expected 'normal' or 'bounds'")


class _ProgramCache(dict):
  """Compiled programs, shared by ``replace``d models. Compared and hashed by identity, so the
  model's pytree structure stays the same as programs are added (no retrace under jit)."""

  __eq__ = object.__eq__
  __ne__ = object.__ne__
  __hash__ = object.__hash__


@struct.dataclass
class OctoModel:
  """Module + params + metadata. A pytree over (params, example_batch, dataset_statistics)."""

  module: OctoModule = struct.field(pytree_node=False)
  text_processor: Any = struct.field(pytree_node=False)
  config: dict = struct.field(pytree_node=False)
  params: dict
  example_batch: dict
  dataset_statistics: Optional[dict]
  t5_configs: dict = struct.field(pytree_node=False, default_factory=dict)
  _cache: dict = struct.field(pytree_node=False, default_factory=_ProgramCache, repr=False)

  # ---- building -------------------------------------------------------------------------------

  @staticmethod
  def build_module(config: Data, *, dtype: Any = jnp.float32, attention_impl: str = "einsum",
                   remat: bool = False, t5_configs: Optional[Mapping[str, Any]] = None,
                   hf_config_dirs: Sequence[str | os.PathLike] = ()) -> tuple[OctoModule, dict]:
    """(OctoModule for ``config["model"]``, {encoder: T5 config}) with T5 configs resolved."""
    t5 = dict(t5_configs or {})
    for enc in _lang_encoders(config["model"]).values():
      if enc not in t5:
        t5[enc] = hf_config.resolve_t5_config(enc, hf_config_dirs)
    module = OctoModule.from_model_config(config["model"], dtype=dtype,
                                          attention_impl=attention_impl, remat=remat,
                                          t5_configs=t5)
    return module, t5

  @classmethod
  def abstract_params(cls, config: Data, example_batch: Data, **build_kwargs: Any) -> dict:
    """The param tree (ShapeDtypeStructs) ``from_config`` would create, without computing it."""
    module, _ = cls.build_module(config, **build_kwargs)
    obs, task = example_batch["observation"], example_batch["task"]
    return jax.eval_shape(partial(module.init, train=False), jax.random.PRNGKey(0), obs, task,
                          obs["timestep_pad_mask"])["params"]

  @classmethod
  def from_config(cls, config: Data, example_batch: Data, text_processor: Any = None,
                  verbose: bool = False, rng: Optional[jax.Array] = None,
                  dataset_statistics: Optional[Data] = None, *, dtype: Any = jnp.float32,
                  attention_impl: str = "einsum", remat: bool = False,
                  t5_configs: Optional[Mapping[str, Any]] = None,
                  hf_config_dirs: Sequence[str | os.PathLike] = ()) -> "OctoModel":
    """Fresh params for ``config`` (official layout, ``config["model"]`` of ModuleSpecs).

    ``text_processor``: an object with ``encode(texts)``, None (feed ids / embeddings), or
    ``"config"`` to build the config's own. ``dtype`` is the compute dtype (params stay fp32).
    """
    config = dict(config)
    module, t5 = cls.build_module(config, dtype=dtype, attention_impl=attention_impl, remat=remat,
                                  t5_configs=t5_configs, hf_config_dirs=hf_config_dirs)
    batch = jax.tree_util.tree_map(lambda x: np.asarray(x)[:1], dict(example_batch))
    obs, task = batch["observation"], batch["task"]
    rng = jax.random.PRNGKey(0) if rng is None else rng
    # The init's three phases are timed: on an H200 the build took ~100 s, 93.0 s of it the
    # XLA compile of this init (octo-tiny, 2026-12-22), whose every param draw unrolls threefry
    # in the default GPU lowering; JAX's threefry kernel gives the same bits from less HLO.
    kernel = init_rng_kernel()
    t0 = time.perf_counter()
    with threefry_gpu_kernel(kernel):
      lowered = jax.jit(lambda r: module.init(r, obs, task, obs["timestep_pad_mask"],
                                              train=False)).lower(rng)
    t1 = time.perf_counter()
    compiled = _compile_once(lowered)
    t2 = time.perf_counter()
    params = jax.block_until_ready(compiled(rng)["params"])
    init_s = (t1 - t0, t2 - t1, time.perf_counter() - t2)
    if isinstance(text_processor, str) and text_processor == "config":
      text_processor = make_text_processor(config, t5_configs=t5)
    model = cls(module=module, text_processor=text_processor, config=config, params=params,
                example_batch=batch, dataset_statistics=dataset_statistics, t5_configs=t5)
    (log.warning if verbose else log.info)(
        "OctoModel: %d params (%d without hf_model); init lowered in %.1f s, compiled in %.1f s, "
        "ran in %.1f s (threefry: %s)", param_count(params, None), param_count(params), *init_s,
        "GPU kernel" if kernel else f"{jax.default_backend()} default lowering")
    return model

  @classmethod
  def load_pretrained(cls, checkpoint_path: str | os.PathLike, step: Optional[int] = None, *,
                      dtype: Any = jnp.float32, attention_impl: str = "einsum",
                      remat: bool = False, hf_config_dirs: Sequence[str | os.PathLike] = (),
                      text_processor: Any = "config") -> "OctoModel":
    """Load a checkpoint in the official layout (ours or one written by the official code)."""
    path = Path(checkpoint_path)
    if str(checkpoint_path).startswith(("hf://", "gs://")):
      raise ValueError(f"{checkpoint_path}: only local directories can be loaded (download first)")
    config = ckpt.read_config(path)
    batch = ckpt.read_example_batch(path)
    stats = ckpt.read_dataset_statistics(path)
    raw, step = ckpt.read_params(path, step)

    dirs = list(hf_config_dirs) + [path]
    t5 = {}
    for name, enc in _lang_encoders(config["model"]).items():
      stored = raw.get("octo_transformer", {}).get(f"task_tokenizers_{name}", {}).get("hf_model")
      if hf_config.find_config_json(enc, dirs) is not None or stored is None \
          or enc in hf_config.KNOWN_T5_BASE:
        t5[enc] = hf_config.resolve_t5_config(enc, dirs)
      else:
        t5[enc] = hf_config.t5_config_from_params(stored)
        log.info("T5 config for %r inferred from the stored hf_model params", enc)
    module = OctoModule.from_model_config(config["model"], dtype=dtype,
                                          attention_impl=attention_impl, remat=remat,
                                          t5_configs=t5)
    obs, task = batch["observation"], batch["task"]
    shapes = jax.eval_shape(partial(module.init, train=False), jax.random.PRNGKey(0), obs, task,
                            obs["timestep_pad_mask"])["params"]
    params = _match_tree(raw, shapes, f"{path}/{step}")
    if isinstance(text_processor, str) and text_processor == "config":
      try:
        text_processor = make_text_processor(config, search_dirs=[path], t5_configs=t5)
      except UnknownModuleError as e:  # the params are still usable with ids / embeddings
        log.warning("%s; loading with text_processor=None", e)
        text_processor = None
    log.info("loaded %s step %d: %d params (%d without hf_model)", path, step,
             param_count(params, None), param_count(params))
    return cls(module=module, text_processor=text_processor, config=config, params=params,
               example_batch=batch, dataset_statistics=stats, t5_configs=t5)

  def save_pretrained(self, step: int, checkpoint_path: str | os.PathLike) -> Path:
    """Write the official layout under ``checkpoint_path`` (step dir replaced atomically)."""
    if jax.process_index() != 0:
      return Path(checkpoint_path) / str(int(step))
    out = ckpt.write_params(checkpoint_path, step, self.params)
    ckpt.write_metadata(checkpoint_path, self.config, self.example_batch, self.dataset_statistics)
    return out

  # ---- tasks and language -------------------------------------------------------------------

  def create_tasks(self, goals: Optional[Data] = None,
                   texts: Optional[Sequence[str]] = None) -> dict[str, Any]:
    """Tasks from goal images and/or instructions, with the official pad-mask conventions."""
    if goals is None and texts is None:
      raise ValueError("create_tasks: pass goals and/or texts")
    tasks: dict[str, Any] = {"pad_mask_dict": {}}
    if goals is not None:
      tasks.update(goals)
      tasks["pad_mask_dict"].update({k: np.ones(np.shape(v)[:1], bool) for k, v in goals.items()})
    else:
      n = len(texts)
      for k, v in self.example_batch["task"].items():
        if k not in ("pad_mask_dict", "language_instruction"):
          tasks[k] = np.zeros((n, *np.shape(v)[1:]), np.asarray(v).dtype)
          tasks["pad_mask_dict"][k] = np.zeros(n, bool)
    if texts is not None:
      if self.text_processor is None:
        raise ValueError("create_tasks(texts=...): this model has text_processor null; feed "
                         "tasks['language_instruction'] = {'input_ids', 'attention_mask'} or "
                         "embeddings directly")
      tasks["language_instruction"] = list(texts)
      tasks["pad_mask_dict"]["language_instruction"] = np.ones(len(texts), bool)
    else:
      n = jax.tree_util.tree_leaves(goals)[0].shape[0]
      tasks["language_instruction"] = [""] * n
      tasks["pad_mask_dict"]["language_instruction"] = np.zeros(n, bool)
    if self.text_processor is not None:
      tasks["language_instruction"] = self.text_processor.encode(tasks["language_instruction"])
    else:
      del tasks["language_instruction"]
    if "language_instruction" in tasks and "language_instruction" in self.example_batch["task"]:
      _verify_shapes({"language_instruction": tasks["language_instruction"]}, "tasks",
                     {"language_instruction": self.example_batch["task"]["language_instruction"]},
                     starting_dim=1)
    return tasks

  def encode_language(self, language_instruction: Data) -> np.ndarray:
    """T5 outputs (B, L, d) for token ids, computed once per unique (ids, mask) row."""
    toks = _language_tokenizers(self.module)
    if not toks:
      raise ValueError("encode_language: the model has no LanguageTokenizer with an encoder")
    if len(toks) > 1:
      raise ValueError(f"encode_language: several language encoders {sorted(toks)} read the same "
                       "language_instruction; precomputing is ambiguous")
    name, tok = next(iter(toks.items()))
    ids = np.asarray(language_instruction["input_ids"]).astype(np.int32)
    am = np.asarray(language_instruction.get("attention_mask", np.ones_like(ids))).astype(np.int32)
    rows, inverse = np.unique(np.concatenate([ids, am], axis=1), axis=0, return_inverse=True)
    key = ("t5", name, id(self.module))
    if key not in self._cache:
      defn = tok.clone(parent=None)
      self._cache[key] = jax.jit(lambda p, i, m: defn.apply({"params": p}, i, m, method="encode"))
    sub = self.params["octo_transformer"][f"task_tokenizers_{name}"]
    n = len(rows)
    padded = np.concatenate([rows, np.repeat(rows[:1], (1 << (n - 1).bit_length()) - n, 0)])
    emb = np.asarray(self._cache[key](sub, padded[:, :ids.shape[1]], padded[:, ids.shape[1]:]))
    return emb[np.reshape(inverse, -1)]  # (padding to a power of 2 bounds the recompiles)

  def encode_tasks(self, tasks: Data) -> dict[str, Any]:
    """``tasks`` with ``language_instruction`` replaced by its (frozen) T5 embeddings.

    The LanguageTokenizer uses an embedding array as is, so the model output is unchanged while
    the train / eval step no longer runs T5. Already-encoded tasks are returned unchanged.
    """
    lang = tasks.get("language_instruction")
    if lang is None or is_precomputed_language(lang) or not _language_tokenizers(self.module):
      return dict(tasks)
    return {**tasks, "language_instruction": self.encode_language(lang)}

  def embed_instructions(self, texts: Sequence[str]) -> np.ndarray:
    """(len(texts), L, d) embeddings, cached per string: build a table once, index it per step."""
    if self.text_processor is None:
      raise ValueError("embed_instructions: the model has text_processor null")
    name = next(iter(_language_tokenizers(self.module)), None)
    weights = self.params["octo_transformer"].get(f"task_tokenizers_{name}", {})
    leaf = jax.tree_util.tree_leaves(weights)[0] if weights else None
    # keyed by the T5 weights' identity (kept alive in the entry, so the id is never reused):
    # a model replaced with other T5 weights recomputes
    _, cache = self._cache.setdefault(("text_embeddings", id(self.module), id(leaf)), (leaf, {}))
    todo = sorted({t for t in texts if t not in cache})
    if todo:
      emb = self.encode_language(self.text_processor.encode(todo))
      cache.update(zip(todo, emb))
    return np.stack([cache[t] for t in texts])

  # ---- running ----------------------------------------------------------------------------

  def _jit(self, name: str, fn: Any, static_argnames: Sequence[str] = (),
           compile_as: str = "default") -> Any:
    """``compile_as`` names a compilation.SAMPLE_GEMM_OPTIONS set, part of the program's key."""
    key = (name, id(self.module), compile_as)  # a replaced module must not reuse another's program
    if key not in self._cache:
      self._cache[key] = jax.jit(fn, static_argnames=tuple(static_argnames),
                                 compiler_options=gemm_compiler_options(compile_as))
    return self._cache[key]

  def _check_inputs(self, observations: Data, tasks: Data) -> None:
    _verify_shapes(observations, "observations", self.example_batch["observation"], 2)
    task_ex = {k: v for k, v in self.example_batch["task"].items() if k != "language_instruction"}
    _verify_shapes({k: v for k, v in tasks.items() if k != "language_instruction"}, "tasks",
                   task_ex, 1)

  def run_transformer(self, observations: Data, tasks: Data,
                      timestep_pad_mask: Optional[jax.Array] = None,
                      train: bool = False) -> dict[str, Any]:
    """Transformer outputs {group name: TokenGroup}, plus "task" and "obs" concatenations."""
    if timestep_pad_mask is None:
      timestep_pad_mask = observations["timestep_pad_mask"]
    self._check_inputs(observations, tasks)
    module = self.module

    def run(params, obs, tsk, tpm, train):
      return module.apply({"params": params}, obs, tsk, tpm, train=train,
                          method="octo_transformer")

    return self._jit("run_transformer", run, ("train",))(self.params, observations, tasks,
                                                          timestep_pad_mask, train=train)

  def sample_actions(self, observations: Data, tasks: Data,
                     unnormalization_statistics: Optional[Data] = None,
                     normalization_type: Any = NormalizationType.NORMAL,
                     timestep_pad_mask: Optional[jax.Array] = None, train: bool = False,
                     argmax: bool = False, sample_shape: Sequence[int] = (),
                     rng: Optional[jax.Array] = None, temperature: float = 1.0,
                     noise: Optional[tuple] = None, head: str = "action",
                     clip_x0: Optional[float] = None) -> jax.Array:
    """Actions (*sample_shape, B, action_horizon, action_dim) for the window's last step.

    One jitted call: a transformer pass, then the head's sampler (a ``lax.scan`` for diffusion).
    ``noise=(x_init, z)`` replaces the diffusion draws and ``clip_x0`` picks the diffusion update
    (None: the official one; see DiffusionActionHead.predict_action).
    With ``unnormalization_statistics`` (e.g. ``dataset_statistics[name]["action"]``) actions are
    mapped back to dataset units where ``mask`` is True.
    """
    if timestep_pad_mask is None:
      timestep_pad_mask = observations["timestep_pad_mask"]
    if head not in self.module.heads:
      raise KeyError(f"sample_actions: no head {head!r} (have {sorted(self.module.heads)})")
    self._check_inputs(observations, tasks)
    stats = _stats_arrays(unnormalization_statistics)
    kind = NormalizationType(getattr(normalization_type, "value", normalization_type))
    module = self.module

    def sample(params, obs, tsk, tpm, rng, noise, stats, *, train, argmax, sample_shape,
               temperature, head, kind, clip_x0):
      def body(mdl):
        outputs = mdl.octo_transformer(obs, tsk, tpm, train=train)
        kwargs = dict(train=train, sample_shape=sample_shape, clip_x0=clip_x0,
                      embodiment_action_dim=None if stats is None else stats["mean"].shape[-1])
        if noise is not None:
          kwargs["noise"] = noise
        if argmax:
          kwargs.update(argmax=True, temperature=temperature)
        return mdl.heads[head].predict_action(outputs, rng=rng, **kwargs)
      actions = module.apply({"params": params}, method=body)
      if stats is not None:
        actions = _unnormalize(actions, stats, kind)
      return actions

    fn = self._jit("sample_actions", sample,
                   ("train", "argmax", "sample_shape", "temperature", "head", "kind", "clip_x0"),
                   compile_as=sample_gemm())
    return fn(self.params, observations, tasks, timestep_pad_mask, rng, noise, stats, train=train,
              argmax=argmax, sample_shape=tuple(sample_shape), temperature=temperature,
              head=head, kind=kind, clip_x0=None if clip_x0 is None else float(clip_x0))

  def loss_fn(self, params: Data, batch: Data, rng: jax.Array, train: bool = True,
              head: str = "action") -> tuple[jax.Array, dict[str, jax.Array]]:
    """Pure head loss on an official-format batch (observation, task, action, action_pad_mask)."""
    obs = batch["observation"]
    tpm = obs["timestep_pad_mask"]
    apm = batch.get("action_pad_mask", jnp.ones_like(batch["action"], dtype=bool))
    return self.module.apply({"params": params}, obs, batch["task"], tpm, batch["action"], apm,
                             train=train, head=head, method="loss", rngs={"dropout": rng})


def init_rng_kernel() -> bool:
  """Whether a model init here lowers threefry to JAX's GPU kernel: on GPU, unless
  $MJX_OCTO_INIT_RNG_KERNEL is 0, once a probe draw under it has compiled and run (a jaxlib
  without the kernel falls back to the default lowering, with a warning, once per process)."""
  backend = jax.default_backend()
  if backend != "gpu" or env_switched_off(INIT_RNG_KERNEL_ENV):
    return False
  if backend not in _kernel_works:
    try:
      with threefry_gpu_kernel():
        probe = jax.jit(lambda k: jax.random.bits(k, (3, 5))).lower(jax.random.PRNGKey(0))
      jax.block_until_ready(probe.compile()(jax.random.PRNGKey(0)))
      _kernel_works[backend] = True
    except Exception as e:  # noqa: BLE001 - any failure means: use the default lowering
      log.warning("JAX's GPU threefry kernel did not compile or run here (%s: %s); model inits "
                  "use the default lowering", type(e).__name__, str(e)[:200])
      _kernel_works[backend] = False
  return _kernel_works[backend]


def _compile_once(lowered: Any) -> Any:
  """Compile a run-once program (init) cheaply: on CPU, XLA's backend optimisation is mostly
  compile time for no gain (3x faster for the tiny model); elsewhere, the default."""
  if jax.default_backend() == "cpu":
    try:
      return lowered.compile(compiler_options={"xla_backend_optimization_level": 0})
    except Exception:  # noqa: BLE001 - an XLA that does not know the option
      pass
  return lowered.compile()


def _match_tree(raw: Data, shapes: Data, where: str) -> dict[str, Any]:
  """Stored params checked against the module's tree: every key present, every shape equal."""
  flat_raw = {"/".join(k): v for k, v in tu.flatten_dict(dict(raw)).items()}
  flat_exp = {"/".join(k): v for k, v in tu.flatten_dict(dict(shapes)).items()}
  missing = sorted(set(flat_exp) - set(flat_raw))
  extra = sorted(set(flat_raw) - set(flat_exp))
  bad = [f"{k}: stored {np.shape(flat_raw[k])} vs model {tuple(flat_exp[k].shape)}"
         for k in flat_exp if k in flat_raw and np.shape(flat_raw[k]) != tuple(flat_exp[k].shape)]
  if missing or extra or bad:
    raise ckpt.CheckpointError(
        f"{where}: params do not match config.json's model: missing {missing[:10]}"
        f"{' ...' if len(missing) > 10 else ''}, unexpected {extra[:10]}"
        f"{' ...' if len(extra) > 10 else ''}, shape mismatches {bad[:10]}")
  out = {tuple(k.split("/")): jnp.asarray(flat_raw[k], dtype=flat_exp[k].dtype) for k in flat_exp}
  return tu.unflatten_dict(out)
