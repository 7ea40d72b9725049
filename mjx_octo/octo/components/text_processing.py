"""Instruction text -> T5 token ids, with or without the real T5 vocabulary.

Octo 1.5 tokenizes instructions with HF's ``t5-base`` tokenizer (max_length 16, padding to
max_length, truncation). We cannot assume ``transformers`` or network access, so there are
two backends behind one interface:

* ``SentencePieceTextProcessor`` reads a local T5 ``spiece.model`` with the optional
  ``sentencepiece`` package. Its ids are the ones the pretrained T5 encoder was trained on.
* ``HashWordTextProcessor`` needs no vocabulary: it hashes each word into ``[2, vocab_size)``.
  It is deterministic across processes and machines, which is all a model trained from
  scratch (or finetuned with a frozen, vocabulary-agnostic encoder) needs, but its ids mean
  nothing to a pretrained T5. ``describe()`` says so, so logs show which one ran.

Both follow the T5 convention: ids, truncated to ``max_length - 1``, then EOS=1, then PAD=0
up to ``max_length``; ``attention_mask`` is 1 on the ids and the EOS.
"""

from __future__ import annotations

import abc
import glob
import hashlib
import logging
import os
import re
import unicodedata
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

logger = logging.getLogger(__name__)

PAD_ID = 0
EOS_ID = 1
UNK_ID = 2
DEFAULT_MAX_LENGTH = 16  # octo 1.5's HFTokenizer max_length
T5_BASE_VOCAB_SIZE = 32128
SPIECE_ENV = "MJX_OCTO_SPIECE_MODEL"  # path to a spiece.model (or a folder holding one)
_HASH_NAMES = ("hash", "hash-word", "hash-word-v1")

Texts = str | bytes | Sequence[str | bytes] | np.ndarray


def _as_text_list(texts: Texts) -> list[str]:
  """Normalise one text or a batch (strs, bytes or a numpy array of them) to a list of str."""
  if isinstance(texts, (str, bytes)):
    texts = [texts]
  elif isinstance(texts, np.ndarray):
    texts = texts.reshape(-1).tolist()
  out = []
  for i, t in enumerate(texts):
    if isinstance(t, bytes):  # tf.data / RLDS give instructions as bytes
      t = t.decode("utf-8")
    if not isinstance(t, str):
      raise TypeError(f"text processor: item {i} is {type(t).__name__}, expected str or bytes")
    out.append(t)
  return out


class TextProcessor(abc.ABC):
  """Turns instructions into fixed-length T5 inputs; subclasses only map text to ids."""

  name: str = "abstract"

  def __init__(self, vocab_size: int, max_length: int = DEFAULT_MAX_LENGTH):
    if max_length < 1:
      raise ValueError(f"{type(self).__name__}: max_length must be >= 1 (room for EOS), "
                       f"got {max_length}")
    if vocab_size < 3:
      raise ValueError(f"{type(self).__name__}: vocab_size must be >= 3 (PAD, EOS, UNK), "
                       f"got {vocab_size}")
    self.vocab_size = int(vocab_size)
    self.max_length = int(max_length)

  @abc.abstractmethod
  def token_ids(self, text: str) -> list[int]:
    """Ids of one text, without EOS or padding."""

  @abc.abstractmethod
  def describe(self) -> str:
    """One line for logs: which backend, which vocabulary, and what it is good for."""

  def encode(self, texts: Texts) -> dict[str, np.ndarray]:
    """Batch of texts -> {"input_ids", "attention_mask"}, each (B, max_length) int32."""
    batch = _as_text_list(texts)
    ids = np.full((len(batch), self.max_length), PAD_ID, np.int32)
    mask = np.zeros((len(batch), self.max_length), np.int32)
    for row, text in enumerate(batch):
      toks = self.token_ids(text)[: self.max_length - 1] + [EOS_ID]
      ids[row, : len(toks)] = toks
      mask[row, : len(toks)] = 1
    return {"input_ids": ids, "attention_mask": mask}

  def __call__(self, texts: Texts) -> dict[str, np.ndarray]:
    return self.encode(texts)

  def __repr__(self) -> str:
    return f"<{type(self).__name__}: {self.describe()}>"


class HashWordTextProcessor(TextProcessor):
  """Offline tokenizer with no vocabulary: one id per word, from a keyed BLAKE2b hash.

  A text is NFKC-normalised and case-folded, then split into words (runs of ``\\w``) and
  single punctuation marks. Each piece gets ``2 + h % (vocab_size - 2)``, where ``h`` is the
  first 8 bytes, little-endian, of ``blake2b(piece_utf8, digest_size=8, person=b"mjx_octo.hw1")``.
  Python's ``hash()`` is salted per process, so it is deliberately not used. Distinct words
  may collide (birthday bound: ~sqrt(vocab_size) distinct words); that is fine for a fixed
  set of task instructions. Changing any of this changes ids: bump the ``v1`` in the name.
  """

  name = "hash-word-v1"
  _PERSON = b"mjx_octo.hw1"
  _PIECES = re.compile(r"\w+|[^\w\s]")

  def __init__(self, vocab_size: int = T5_BASE_VOCAB_SIZE, max_length: int = DEFAULT_MAX_LENGTH,
               reason: str | None = None):
    super().__init__(vocab_size, max_length)
    self.reason = reason  # why this fallback is in use, for describe()

  def pieces(self, text: str) -> list[str]:
    return self._PIECES.findall(unicodedata.normalize("NFKC", text).casefold())

  def piece_id(self, piece: str) -> int:
    digest = hashlib.blake2b(piece.encode("utf-8"), digest_size=8, person=self._PERSON).digest()
    return 2 + int.from_bytes(digest, "little") % (self.vocab_size - 2)

  def token_ids(self, text: str) -> list[int]:
    return [self.piece_id(p) for p in self.pieces(text)]

  def describe(self) -> str:
    why = f"; fallback because {self.reason}" if self.reason else ""
    return (f"{self.name} (offline word hash into ids [2, {self.vocab_size}), "
            f"max_length={self.max_length}; NOT the T5 vocabulary, so a pretrained T5 "
            f"encoder sees arbitrary tokens{why})")


class SentencePieceTextProcessor(TextProcessor):
  """A real T5 vocabulary from a local ``spiece.model`` (needs the ``sentencepiece`` package).

  Matches HF's slow ``T5Tokenizer`` (legacy mode, octo's transformers 4.36) on ordinary
  text: sentencepiece ids, truncated, then EOS. HF's extra sentinel ids (``<extra_id_*>``)
  are not produced; instructions never contain them.
  """

  name = "sentencepiece"

  def __init__(self, model_path: str | os.PathLike, vocab_size: int | None = None,
               max_length: int = DEFAULT_MAX_LENGTH):
    path = Path(model_path)
    if path.is_dir():
      path = path / "spiece.model"
    if not path.is_file():
      raise FileNotFoundError(f"SentencePieceTextProcessor: no sentencepiece model at {path}")
    try:
      import sentencepiece  # optional dependency, only for this backend
    except ImportError as e:
      raise ImportError("SentencePieceTextProcessor needs the optional 'sentencepiece' package "
                        "(pip install sentencepiece), or use the 'hash-word' fallback") from e
    sp = sentencepiece.SentencePieceProcessor(model_file=str(path))
    if sp.pad_id() != PAD_ID or sp.eos_id() != EOS_ID:
      raise ValueError(f"SentencePieceTextProcessor: {path} is not a T5 vocabulary "
                       f"(pad_id={sp.pad_id()}, eos_id={sp.eos_id()}; T5 needs pad=0, eos=1)")
    pieces = sp.get_piece_size()
    vocab_size = pieces if vocab_size is None else vocab_size
    if pieces > vocab_size:
      raise ValueError(f"SentencePieceTextProcessor: {path} has {pieces} pieces but the "
                       f"encoder's vocab_size is {vocab_size}; ids would overflow the embedding")
    super().__init__(vocab_size, max_length)
    self.path = path
    self._sp = sp

  def token_ids(self, text: str) -> list[int]:
    return list(self._sp.encode(text, out_type=int))

  def describe(self) -> str:
    return (f"{self.name} T5 vocabulary ({self.path}, {self._sp.get_piece_size()} pieces, "
            f"encoder vocab {self.vocab_size}, max_length={self.max_length})")


def _hf_cache_candidates(name: str) -> list[Path]:
  """spiece.model files for HF model ``name`` already in the local HF cache (no network)."""
  names = {name, {"t5-base": "google-t5/t5-base"}.get(name, name)}
  if name == "auto":
    names = {"t5-base", "google-t5/t5-base"}
  hub = Path(os.environ.get("HF_HUB_CACHE") or Path(
      os.environ.get("HF_HOME", Path.home() / ".cache" / "huggingface")) / "hub")
  found = []
  for n in sorted(names):
    pattern = str(hub / f"models--{n.replace('/', '--')}" / "snapshots" / "*" / "spiece.model")
    found += [Path(p) for p in sorted(glob.glob(pattern))]
  return found


def _unwrap_spec(spec: Mapping[str, Any], max_length: int) -> tuple[Any, int]:
  """Octo ModuleSpec dict of ``HFTokenizer`` -> (tokenizer name, max_length)."""
  kwargs = spec.get("kwargs", spec)
  name = kwargs.get("tokenizer_name", kwargs.get("spec"))
  if not isinstance(name, str):
    raise ValueError(f"make_text_processor: spec dict {dict(spec)!r} has no 'tokenizer_name' "
                     "(expected octo's HFTokenizer ModuleSpec or {'spec': ...})")
  tok_kwargs = kwargs.get("tokenizer_kwargs") or {}
  return name, int(tok_kwargs.get("max_length", kwargs.get("max_length", max_length)))


def _is_explicit_path(spec: str | os.PathLike) -> bool:
  """A path, not a name: a PathLike, an existing file or spiece folder, or path syntax.

  A bare existing folder without ``spiece.model`` (octo runs with a ``t5-base/`` folder of
  just ``config.json`` in the cwd) still counts as a name, and so do HF repo ids.
  """
  if isinstance(spec, os.PathLike):
    return True
  path = Path(spec).expanduser()
  return (path.is_file() or (path.is_dir() and (path / "spiece.model").is_file())
          or path.suffix == ".model" or spec.startswith(("/", "./", "../", "~")))


def make_text_processor(spec_or_path: Any = "auto", vocab_size: int = T5_BASE_VOCAB_SIZE,
                        max_length: int = DEFAULT_MAX_LENGTH,
                        allow_fallback: bool = True) -> TextProcessor:
  """Pick a backend from a spec; only explicit paths are strict.

  * a ``TextProcessor``: returned as is.
  * ``None``, ``"hash"``, ``"hash-word"``: the word-hash fallback.
  * a path to a ``.model`` file or a folder holding ``spiece.model``: sentencepiece; errors
    if the file or the package is missing.
  * ``"auto"`` or a HF name such as ``"t5-base"`` (also octo's ``HFTokenizer`` ModuleSpec
    dict): ``$MJX_OCTO_SPIECE_MODEL``, else that model's ``spiece.model`` in the local HF cache,
    read with sentencepiece; if neither is usable, the hash fallback with a warning
    (or an error when ``allow_fallback`` is False).
  """
  if isinstance(spec_or_path, TextProcessor):
    return spec_or_path
  if isinstance(spec_or_path, Mapping):
    spec_or_path, max_length = _unwrap_spec(spec_or_path, max_length)
  if spec_or_path is None or (isinstance(spec_or_path, str) and spec_or_path in _HASH_NAMES):
    return HashWordTextProcessor(vocab_size, max_length)
  if not isinstance(spec_or_path, (str, os.PathLike)):
    raise TypeError(f"make_text_processor: cannot use a {type(spec_or_path).__name__} as a "
                    "spec (give a path, a name such as 't5-base', 'auto' or 'hash')")

  if _is_explicit_path(spec_or_path):
    return SentencePieceTextProcessor(Path(spec_or_path).expanduser(), vocab_size, max_length)

  name = str(spec_or_path)
  candidates = []
  if os.environ.get(SPIECE_ENV):
    candidates.append(Path(os.environ[SPIECE_ENV]))
  candidates += _hf_cache_candidates(name)
  reason = f"no spiece.model for {name!r} (set ${SPIECE_ENV} or pass its path)"
  for cand in candidates:
    try:
      return SentencePieceTextProcessor(cand, vocab_size, max_length)
    except ImportError:
      reason = f"{cand} exists but the optional 'sentencepiece' package is not installed"
      break
    except (FileNotFoundError, ValueError) as e:
      reason = str(e)
  if not allow_fallback:
    raise FileNotFoundError(f"make_text_processor({name!r}): {reason}")
  fallback = HashWordTextProcessor(vocab_size, max_length, reason=reason)
  logger.warning("make_text_processor(%r): using %s", name, fallback.describe())
  return fallback
