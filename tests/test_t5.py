"""T5 encoder parity with the official octo outputs, param layout, and text processors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import serialization, traverse_util

from mjx_octo.octo.components import t5
from mjx_octo.octo.components.t5 import T5Config, T5Encoder
from mjx_octo.octo.components import text_processing as tp

REF = Path("/work/shared/octo_reference")
HF_PREFIX = "octo_transformer/task_tokenizers_language/hf_model/"
NPZ_T5 = "inter.octo_transformer.task_tokenizers_language"  # npz key stem, after "<sc>."
needs_ref = pytest.mark.skipif(not REF.is_dir(), reason=f"reference data not at {REF}")


def _flat(tree) -> dict[str, object]:
  return {"/".join(k): v for k, v in traverse_util.flatten_dict(tree).items()}


@pytest.fixture(scope="module")
def npz():
  return np.load(REF / "tiny_reference.npz")


@pytest.fixture(scope="module")
def tiny_params():
  raw = serialization.msgpack_restore((REF / "tiny_ckpt/0/default/checkpoint").read_bytes())
  return raw["octo_transformer"]["task_tokenizers_language"]["hf_model"]


# --- config -------------------------------------------------------------------------------


@needs_ref
def test_config_from_hf_json():
  assert T5Config.from_json(REF / "hf_configs/t5-base/config.json") == T5Config.t5_base()
  tiny = T5Config.from_json(REF / "hf_configs/tiny_t5_config")  # a folder works too
  assert (tiny.d_model, tiny.d_kv, tiny.d_ff, tiny.num_layers, tiny.num_heads,
          tiny.vocab_size) == (32, 16, 64, 1, 2, 1024)
  assert tiny.activation == "relu" and not tiny.is_gated


def test_config_rejects_unsupported():
  with pytest.raises(ValueError, match="feed_forward_proj"):
    T5Config(feed_forward_proj="gated-foo-bar")
  with pytest.raises(ValueError, match="unsupported activation"):
    T5Config(feed_forward_proj="tanh")
  with pytest.raises(ValueError, match="model_type"):
    T5Config.from_dict({"model_type": "umt5"})
  with pytest.raises(ValueError, match="num_heads"):
    T5Config(num_heads=0)
  gated = T5Config.from_dict({"feed_forward_proj": "gated-gelu", "d_model": 8})
  assert gated.is_gated and gated.activation == "gelu_new" and gated.d_model == 8


# --- param layout -------------------------------------------------------------------------


@needs_ref
def test_t5_base_param_tree_matches_octo_manifest():
  cfg = T5Config.t5_base()
  ids = jnp.zeros((1, 16), jnp.int32)
  shapes = jax.eval_shape(T5Encoder(cfg).init, jax.random.PRNGKey(0), ids, ids)["params"]
  ours = {k: tuple(v.shape) for k, v in _flat(shapes).items()}
  manifest = json.loads((REF / "octo_base_1.5.params.json").read_text())
  ref = {k[len(HF_PREFIX):]: tuple(v["shape"]) for k, v in manifest.items()
         if k.startswith(HF_PREFIX)}
  assert sorted(set(ours) ^ set(ref)) == []
  assert ours == ref
  assert sum(math.prod(s) for s in ours.values()) == 109_628_544 == cfg.num_params()
  assert all(v["dtype"] == "float32" for k, v in manifest.items() if k.startswith(HF_PREFIX))


@needs_ref
def test_tiny_param_tree_matches_checkpoint(tiny_params):
  cfg = T5Config.from_json(REF / "hf_configs/tiny_t5_config")
  ids = jnp.zeros((1, 16), jnp.int32)
  shapes = jax.eval_shape(T5Encoder(cfg).init, jax.random.PRNGKey(0), ids, ids)["params"]
  assert {k: v.shape for k, v in _flat(shapes).items()} == \
      {k: v.shape for k, v in _flat(tiny_params).items()}


def test_gated_param_names():
  cfg = T5Config(d_model=8, d_kv=4, d_ff=16, num_layers=2, num_heads=2, vocab_size=11,
                 feed_forward_proj="gated-gelu")
  ids = jnp.zeros((1, 5), jnp.int32)
  names = set(_flat(jax.eval_shape(T5Encoder(cfg).init, jax.random.PRNGKey(0), ids)["params"]))
  ff = "encoder/block/1/layer/1/DenseReluDense"
  assert {f"{ff}/wi_0/kernel", f"{ff}/wi_1/kernel", f"{ff}/wo/kernel"} <= names
  assert not any("/wi/" in n for n in names)
  assert sum("relative_attention_bias" in n for n in names) == 1


# --- parity with the official outputs ------------------------------------------------------


@needs_ref
@pytest.mark.parametrize("sc", ["lang", "goal"])
def test_tiny_parity_with_reference(npz, tiny_params, sc):
  cfg = T5Config.from_json(REF / "hf_configs/tiny_t5_config")
  ids = npz[f"inputs.task_{sc}.language_instruction.input_ids"]
  mask = npz[f"inputs.task_{sc}.language_instruction.attention_mask"]
  out, state = T5Encoder(cfg).apply({"params": tiny_params}, ids, mask,
                                    capture_intermediates=True, mutable=["intermediates"])
  # octo's LanguageTokenizer returns last_hidden_state as its tokens.
  np.testing.assert_allclose(out, npz[f"{sc}.{NPZ_T5}.tokens"], atol=1e-4, rtol=1e-4)
  inter = {k.replace("/", "."): v for k, v in _flat(state["intermediates"]).items()}
  checked = 0
  for key in npz.files:
    if key.startswith(f"{sc}.{NPZ_T5}.hf_model."):
      ours = inter[key.split(".hf_model.", 1)[1] + ".__call__"][0]
      np.testing.assert_allclose(ours, npz[key], atol=1e-4, rtol=1e-4, err_msg=key)
      checked += 1
  assert checked == 6  # q, k, v, o, wi, wo

  jitted = jax.jit(lambda p, i, m: T5Encoder(cfg).apply({"params": p}, i, m))
  np.testing.assert_allclose(jitted(tiny_params, ids.astype(np.int64), mask.astype(bool)), out,
                             atol=1e-6, rtol=1e-6)


# --- multi-layer math vs an independent float64 numpy version -----------------------------


def _bucket(rel: int, num_buckets: int, max_distance: int) -> int:
  """T5 bucket of one relative position (key - query), written from the definition."""
  half = num_buckets // 2
  base = half if rel > 0 else 0
  n = abs(rel)
  exact = half // 2
  if n < exact:
    return base + n
  return base + min(half - 1, exact + int(math.log(n / exact) / math.log(max_distance / exact)
                                              * (half - exact)))


def test_bucket_values():
  got = t5.relative_position_buckets(1, 400, 32, 128)[0]  # query 0: rel = key position
  assert got[:8].tolist() == [0] + [17 + i for i in range(7)]
  assert [got[n] for n in (8, 16, 32, 64, 127, 128, 399)] == [24, 26, 28, 30, 31, 31, 31]
  neg = t5.relative_position_buckets(400, 1, 32, 128)[:, 0]  # key 0: rel = -query
  assert [neg[n] for n in (0, 1, 7, 8, 16, 127, 399)] == [0, 1, 7, 8, 10, 15, 15]
  for nb, md in ((32, 128), (16, 64), (8, 20)):
    full = t5.relative_position_buckets(40, 40, nb, md)
    want = [[_bucket(k - q, nb, md) for k in range(40)] for q in range(40)]
    assert full.tolist() == want


def _numpy_t5(params, cfg: T5Config, ids, mask):
  p = {k: np.asarray(v, np.float64) for k, v in _flat(params).items()}
  rms = lambda x, w: x / np.sqrt((x * x).mean(-1, keepdims=True) + cfg.layer_norm_epsilon) * w
  x = p["shared/embedding"][ids]
  b, l, _ = x.shape
  rel = [[_bucket(k - q, cfg.relative_attention_num_buckets,
                  cfg.relative_attention_max_distance) for k in range(l)] for q in range(l)]
  table = p["encoder/block/0/layer/0/SelfAttention/relative_attention_bias/embedding"]
  bias = table[np.array(rel)].transpose(2, 0, 1)[None]
  bias = bias + np.where(mask > 0, 0.0, np.finfo(np.float32).min)[:, None, None, :]
  for i in range(cfg.num_layers):
    pre = f"encoder/block/{i}/layer"
    h = rms(x, p[f"{pre}/0/layer_norm/weight"])
    split = lambda t: t.reshape(b, l, cfg.num_heads, cfg.d_kv)
    q, k, v = (split(h @ p[f"{pre}/0/SelfAttention/{n}/kernel"]) for n in "qkv")
    logits = np.einsum("bqhd,bkhd->bhqk", q, k) + bias
    w = np.exp(logits - logits.max(-1, keepdims=True))
    w /= w.sum(-1, keepdims=True)
    att = np.einsum("bhqk,bkhd->bqhd", w, v).reshape(b, l, -1)
    x = x + att @ p[f"{pre}/0/SelfAttention/o/kernel"]
    h = rms(x, p[f"{pre}/1/layer_norm/weight"])
    ff = f"{pre}/1/DenseReluDense"
    if cfg.is_gated:
      g = h @ p[f"{ff}/wi_0/kernel"]
      g = 0.5 * g * (1 + np.tanh(math.sqrt(2 / math.pi) * (g + 0.044715 * g ** 3)))
      h = g * (h @ p[f"{ff}/wi_1/kernel"])
    else:
      h = np.maximum(h @ p[f"{ff}/wi/kernel"], 0.0)
    x = x + h @ p[f"{ff}/wo/kernel"]
  return rms(x, p["encoder/final_layer_norm/weight"])


@pytest.mark.parametrize("ffp", ["relu", "gated-gelu"])
def test_multilayer_matches_numpy(ffp):
  cfg = T5Config(d_model=16, d_kv=8, d_ff=24, num_layers=3, num_heads=2, vocab_size=50,
                 relative_attention_num_buckets=8, relative_attention_max_distance=12,
                 feed_forward_proj=ffp)
  rng = np.random.default_rng(0)
  ids = rng.integers(2, 50, (2, 20)).astype(np.int32)
  mask = np.ones((2, 20), np.int32)
  mask[1, 11:] = 0
  ids[1, 11:] = 0
  model = T5Encoder(cfg)
  params = model.init(jax.random.PRNGKey(1), ids, mask)["params"]
  # Non-trivial norm scales and a larger bias table so every param matters.
  params = jax.tree_util.tree_map_with_path(
      lambda path, v: v + 0.3 * jax.random.normal(jax.random.PRNGKey(len(str(path))), v.shape)
      if "layer_norm" in str(path) or "relative" in str(path) else v, params)
  out = np.asarray(model.apply({"params": params}, ids, mask))
  np.testing.assert_allclose(out, _numpy_t5(params, cfg, ids, mask), atol=1e-4, rtol=1e-4)
  assert out.shape == (2, 20, 16)


def test_bfloat16_and_dropout_run():
  cfg = T5Config(d_model=16, d_kv=8, d_ff=24, num_layers=2, num_heads=2, vocab_size=50)
  ids = jnp.arange(2 * 7, dtype=jnp.int32).reshape(2, 7) % 50
  params = T5Encoder(cfg).init(jax.random.PRNGKey(0), ids)["params"]
  ref = T5Encoder(cfg).apply({"params": params}, ids)
  bf = T5Encoder(cfg, dtype=jnp.bfloat16).apply({"params": params}, ids)
  assert bf.dtype == jnp.bfloat16
  np.testing.assert_allclose(np.asarray(bf, np.float32), ref, atol=0.1)
  drop = T5Encoder(cfg).apply({"params": params}, ids, deterministic=False,
                              rngs={"dropout": jax.random.PRNGKey(3)})
  assert np.isfinite(np.asarray(drop)).all() and not np.allclose(drop, ref)
  with pytest.raises(ValueError, match="attention_mask"):
    T5Encoder(cfg).apply({"params": params}, ids, jnp.ones((2, 6), jnp.int32))


# --- text processors ----------------------------------------------------------------------


def test_hash_tokenizer_is_pinned_and_padded():
  proc = tp.make_text_processor("hash", vocab_size=32128)
  assert isinstance(proc, tp.HashWordTextProcessor) and "hash-word-v1" in proc.describe()
  out = proc(["Pick up the red block.", "", b"PICK  up"])
  assert out["input_ids"].shape == out["attention_mask"].shape == (3, 16)
  assert out["input_ids"].dtype == out["attention_mask"].dtype == np.int32
  # Pinned ids: any change to the hashing scheme must show up here (and bump "v1").
  assert out["input_ids"][0].tolist() == [11375, 30531, 2684, 24581, 19102, 27422, 1] + [0] * 9
  assert out["attention_mask"][0].tolist() == [1] * 7 + [0] * 9
  assert out["input_ids"][1].tolist() == [1] + [0] * 15  # the empty task octo uses for goals
  assert out["attention_mask"][1].tolist() == [1] + [0] * 15
  assert out["input_ids"][2, :3].tolist() == [11375, 30531, 1]  # case and spaces ignored
  again = tp.HashWordTextProcessor(32128).encode("pick up the red block .")
  assert again["input_ids"][0].tolist() == out["input_ids"][0].tolist()


def test_hash_tokenizer_truncation_and_range():
  proc = tp.HashWordTextProcessor(vocab_size=1024, max_length=16)
  words = " ".join(f"w{i}" for i in range(40))
  out = proc.encode(words)
  assert out["input_ids"][0, -1] == tp.EOS_ID and out["attention_mask"].sum() == 16
  ids = proc.token_ids(words)
  assert out["input_ids"][0, :15].tolist() == ids[:15]
  assert all(2 <= i < 1024 for i in ids) and len(set(ids)) > 30
  assert tp.HashWordTextProcessor(3).token_ids("a b c") == [2, 2, 2]
  with pytest.raises(ValueError, match="vocab_size"):
    tp.HashWordTextProcessor(vocab_size=2)
  with pytest.raises(TypeError, match="item 1"):
    proc.encode(["ok", 3])


def test_factory_fallback_and_errors(tmp_path, monkeypatch):
  monkeypatch.setenv("HF_HOME", str(tmp_path))  # an empty cache: nothing to find
  monkeypatch.delenv("HF_HUB_CACHE", raising=False)
  monkeypatch.delenv(tp.SPIECE_ENV, raising=False)
  proc = tp.make_text_processor("t5-base", vocab_size=1024)
  assert isinstance(proc, tp.HashWordTextProcessor) and "fallback because" in proc.describe()
  spec = {"module": "octo.components.text_processing", "name": "HFTokenizer", "args": [],
          "kwargs": {"tokenizer_name": "t5-base", "tokenizer_kwargs": {"max_length": 8}}}
  assert tp.make_text_processor(spec, 1024).max_length == 8
  assert tp.make_text_processor(None, 1024).vocab_size == 1024
  with pytest.raises(FileNotFoundError):
    tp.make_text_processor("t5-base", 1024, allow_fallback=False)
  with pytest.raises(FileNotFoundError):
    tp.make_text_processor(str(tmp_path / "missing.model"), 1024)
  with pytest.raises(ValueError, match="tokenizer_name"):
    tp.make_text_processor({"kwargs": {}}, 1024)


def test_sentencepiece_backend(tmp_path, monkeypatch):
  spm = pytest.importorskip("sentencepiece")
  corpus = ["pick up the red block", "open the drawer", "put the cup in the sink",
            "close the door", "push the blue button"] * 20
  spm.SentencePieceTrainer.train(
      sentence_iterator=iter(corpus), model_prefix=str(tmp_path / "spiece"), vocab_size=40,
      pad_id=0, eos_id=1, unk_id=2, bos_id=-1, hard_vocab_limit=False, minloglevel=2)
  sp = spm.SentencePieceProcessor(model_file=str(tmp_path / "spiece.model"))
  proc = tp.make_text_processor(tmp_path, vocab_size=1024)  # a folder holding spiece.model
  assert isinstance(proc, tp.SentencePieceTextProcessor) and "sentencepiece" in proc.describe()
  out = proc(["open the drawer", "pick up the red block " * 10])
  want = sp.encode("open the drawer", out_type=int)
  assert out["input_ids"][0].tolist() == want + [1] + [0] * (15 - len(want))
  assert out["attention_mask"][0].sum() == len(want) + 1
  assert out["input_ids"][1, -1] == 1 and out["attention_mask"][1].all()
  monkeypatch.setenv(tp.SPIECE_ENV, str(tmp_path / "spiece.model"))
  assert isinstance(tp.make_text_processor("auto", 1024), tp.SentencePieceTextProcessor)
  with pytest.raises(ValueError, match="pieces"):
    tp.SentencePieceTextProcessor(tmp_path / "spiece.model", vocab_size=10)
