"""Fine level of OAAFormer (paper Section 3.3): region selection, linear attention, 3D RoPE, the LTM.

* :mod:`.region` -- ``select_region`` / ``region_from_nodes``: fine points entering the LTM.
* :mod:`.linear_attention` -- ``elu_feature_map``, ``linear_attention``, ``MultiHeadLinearAttention``.
* :mod:`.rope` -- ``rope_cos_sin``, ``apply_rope``, ``absolute_position_embedding``.
* :mod:`.ltm` -- ``LinearTransformer`` (``[self, cross] x 3``), ``fine_pe_scale(cfg)``.
"""

from .linear_attention import MultiHeadLinearAttention, elu_feature_map, kernel_scores, linear_attention
from .ltm import LinearTransformer, LinearTransformerLayer, fine_pe_scale
from .region import RegionSelection, region_from_nodes, select_region
from .rope import absolute_position_embedding, apply_rope, position_frequencies, rope_cos_sin, rope_num_pairs

__all__ = [
    "MultiHeadLinearAttention",
    "elu_feature_map",
    "kernel_scores",
    "linear_attention",
    "LinearTransformer",
    "LinearTransformerLayer",
    "fine_pe_scale",
    "RegionSelection",
    "region_from_nodes",
    "select_region",
    "absolute_position_embedding",
    "apply_rope",
    "position_frequencies",
    "rope_cos_sin",
    "rope_num_pairs",
]
