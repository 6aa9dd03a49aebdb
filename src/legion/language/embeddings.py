"""Language embeddings of task descriptions: the shipped cache, centring, similarity.

Training never needs the sentence encoder: every built-in description's embedding by the
default encoder ships in ``cache_minilm.npz`` (with the id of the model that produced it).
A description that is not cached is encoded on demand.

Centring subtracts the mean embedding of the catalogue's descriptions and renormalises:
raw sentence embeddings of related instructions share a large common component (cosines of
0.3–0.97 between the paper's ten tasks), which centring removes.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from functools import cache
from importlib import resources
from pathlib import Path

import numpy as np

from legion.errors import LegionError
from legion.language.encoder import DEFAULT_ENCODER, INSTALL_HINT, TextEncoder, load_encoder

CACHE_FILE = "cache_minilm.npz"
#: Which embedding stands for a task: its canonical description, or the mean over all.
TASK_VECTOR_MODES = ("canonical", "mean")


@dataclass
class EmbeddingCache:
    """Sentence → vector, with the id of the model that produced the vectors."""

    model: str
    vectors: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def dim(self) -> int:
        return len(next(iter(self.vectors.values()))) if self.vectors else 0

    def save(self, path: str | Path) -> None:
        texts = list(self.vectors)
        np.savez_compressed(
            path,
            texts=np.array(texts, dtype=np.str_),
            vectors=np.stack([self.vectors[t] for t in texts]).astype(np.float32),
            meta=np.array(json.dumps({"model": self.model})),
        )

    @classmethod
    def load(cls, path: str | Path) -> EmbeddingCache:
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                texts = [str(t) for t in z["texts"]]
                vecs = z["vectors"].astype(np.float32)
        except (OSError, KeyError, ValueError) as err:
            raise LegionError(f"{path} is not a valid embedding cache: {err}") from None
        return cls(model=meta["model"], vectors=dict(zip(texts, vecs)))


@cache
def shipped_cache() -> EmbeddingCache:
    """The cache that ships with the package (the default encoder's vectors)."""
    with resources.as_file(resources.files("legion.language").joinpath(CACHE_FILE)) as p:
        return EmbeddingCache.load(p)


@cache
def _encoder(spec: str) -> TextEncoder:
    return load_encoder(spec)


def embed(
    texts: Sequence[str],
    encoder: str = DEFAULT_ENCODER,
    caches: Sequence[EmbeddingCache] = (),
) -> np.ndarray:
    """Embeddings of ``texts`` (float32, one row each). With the default encoder, texts found
    in ``caches`` (other shipped caches made by the same encoder, e.g. plan phrases) or in the
    shipped description cache are looked up; the rest come from the live encoder."""
    texts = list(texts)
    out: list[np.ndarray | None] = [None] * len(texts)
    if encoder == DEFAULT_ENCODER:
        for table in (*caches, shipped_cache()):
            for i, t in enumerate(texts):
                if out[i] is None:
                    out[i] = table.vectors.get(t)
    missing = [i for i, v in enumerate(out) if v is None]
    if missing:
        try:
            enc = _encoder(encoder)
        except LegionError as err:
            first = texts[missing[0]]
            raise LegionError(
                f"the description {first!r} is not in the shipped embedding cache and the "
                f"encoder cannot be loaded ({err}); to embed new descriptions: {INSTALL_HINT}"
            ) from None
        vecs = enc.encode([texts[i] for i in missing])
        for i, v in zip(missing, vecs):
            out[i] = v
    return np.stack(out).astype(np.float32)


def normalise(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def centre(vectors: np.ndarray, mean: np.ndarray) -> np.ndarray:
    """Subtract the catalogue mean and renormalise to unit length."""
    return normalise(vectors - mean)


def cosine_matrix(vectors: np.ndarray) -> np.ndarray:
    """Pairwise cosine similarities of the rows of ``vectors``."""
    v = normalise(np.asarray(vectors, dtype=np.float64))
    return v @ v.T


def _raw_task_vectors(specs, encoder: str, mode: str) -> np.ndarray:
    if mode == "canonical":
        return embed([s.description for s in specs], encoder)
    return np.stack([embed(list(s.descriptions), encoder).mean(axis=0) for s in specs])


def catalogue_mean(
    catalogue, encoder: str = DEFAULT_ENCODER, mode: str = "canonical"
) -> np.ndarray:
    """Mean task vector (of the given ``mode``) over every task of ``catalogue``."""
    return _raw_task_vectors(list(catalogue), encoder, mode).mean(axis=0)


def task_vectors(
    tasks: Iterable[str],
    catalogue=None,
    *,
    encoder: str = DEFAULT_ENCODER,
    mode: str = "canonical",
    centred: bool = True,
) -> np.ndarray:
    """One language vector per task, ``(n_tasks, dim)`` float32: the embedding of its
    canonical description (``mode="canonical"``) or the mean over its descriptions
    (``"mean"``), centred over the catalogue (the mean task vector of all its tasks
    subtracted, then renormalised) when ``centred``."""
    from legion.tasks.catalogue import load_catalogue

    if mode not in TASK_VECTOR_MODES:
        raise LegionError(
            f"unknown task-vector mode {mode!r}; valid: {', '.join(TASK_VECTOR_MODES)}"
        )
    cat = catalogue or load_catalogue()
    vecs = _raw_task_vectors([cat.get(t) for t in tasks], encoder, mode)
    if centred:
        vecs = centre(vecs, catalogue_mean(cat, encoder, mode))
    return vecs.astype(np.float32)


def build_cache(catalogue=None, encoder: str = DEFAULT_ENCODER) -> EmbeddingCache:
    """Embed every description of ``catalogue`` with the live encoder."""
    from legion.tasks.catalogue import load_catalogue

    cat = catalogue or load_catalogue()
    enc = _encoder(encoder)
    texts = list(dict.fromkeys(d for spec in cat for d in spec.descriptions))
    vecs = enc.encode(texts)
    return EmbeddingCache(model=enc.name, vectors=dict(zip(texts, vecs)))


def default_cache_path() -> Path:
    """Where the shipped cache lives in a source checkout."""
    return Path(__file__).with_name(CACHE_FILE)
