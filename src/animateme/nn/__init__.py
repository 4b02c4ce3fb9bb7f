"""animateme.nn: spiral convolutions, sparse pooling and the conditioned spiral U-Net denoiser.

Public layout for the denoiser is batch-major ``[B, N, 3]``; the layers in :mod:`.spiral` work
vertex-major ``[N, B, C]``.
"""
from .spiral import ConditionedSpiralBlock, SpiralConv, scipy_to_torch_csr, sparse_pool  # noqa: F401
from .denoiser import (Denoiser, DenoiserConfig, Hierarchy, TimeEmbedding, build_denoiser,  # noqa: F401
                       count_parameters)

__all__ = ["SpiralConv", "ConditionedSpiralBlock", "sparse_pool", "scipy_to_torch_csr",
           "Denoiser", "DenoiserConfig", "build_denoiser", "Hierarchy", "TimeEmbedding", "count_parameters"]
