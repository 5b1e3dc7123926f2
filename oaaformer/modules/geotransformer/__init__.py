"""Coarse level (paper Section 3.2): geometric structure embedding, attention layers, transformer."""

from .attention import MultiHeadAttention, TransformerLayer
from .embedding import (
    GeometricEmbedding,
    GeometricStructureEmbedding,
    angle_knn,
    embedding_indices,
    sinusoidal_embedding,
)
from .transformer import GeometricTransformer

__all__ = [
    "MultiHeadAttention",
    "TransformerLayer",
    "GeometricEmbedding",
    "GeometricStructureEmbedding",
    "angle_knn",
    "embedding_indices",
    "sinusoidal_embedding",
    "GeometricTransformer",
]
