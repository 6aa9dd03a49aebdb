"""Language side information: sentence encoders and task-description embeddings."""

from legion.language.embeddings import (
    EmbeddingCache,
    build_cache,
    catalogue_mean,
    centre,
    cosine_matrix,
    embed,
    shipped_cache,
    task_vectors,
)
from legion.language.encoder import (
    DEFAULT_ENCODER,
    HuggingFaceEncoder,
    SentenceTransformerEncoder,
    TextEncoder,
    load_encoder,
    packaged_model_id,
)

__all__ = [
    "DEFAULT_ENCODER",
    "EmbeddingCache",
    "HuggingFaceEncoder",
    "SentenceTransformerEncoder",
    "TextEncoder",
    "build_cache",
    "catalogue_mean",
    "centre",
    "cosine_matrix",
    "embed",
    "load_encoder",
    "packaged_model_id",
    "shipped_cache",
    "task_vectors",
]
