"""Shared helpers of the texture tests: the tiny synthetic face and simple deformations of it, and
an untrained tiny texture model (any layout, any classes)."""
from __future__ import annotations

import numpy as np


def tiny_texture_model(layout, classes=("eyebrow", "mouth_open"), size=32, residual=True, seed=0, num_steps=50):
    """An untrained TextureModel with tiny networks; a ``num_steps`` schedule (50) keeps the
    full-chain samplers fast in tests."""
    import torch

    from animateme.diffusion.schedule import DiffusionSchedule
    from animateme.texture.autoencoder import AEConfig, TextureAutoencoder
    from animateme.texture.ldm import LDMConfig, TextureDenoiser, TextureModel

    torch.manual_seed(seed)
    ae_cfg = AEConfig(size=size, block_out_channels=(8, 16), norm_num_groups=8, steps=0)
    ae = TextureAutoencoder(ae_cfg).eval()
    c, h, _ = ae_cfg.latent_shape
    ldm_cfg = LDMConfig(latent_channels=c, latent_size=h, num_classes=len(classes), block_out_channels=(16, 16),
                        attention=(False, True), norm_num_groups=8, cross_attention_dim=16, n_tokens=2,
                        attention_head_dim=8, token_hidden=16, residual=residual)
    den = TextureDenoiser(ldm_cfg).eval()
    return TextureModel(ae, den, layout, list(classes), DiffusionSchedule(num_steps=num_steps), ae_cfg, ldm_cfg,
                        {}, {})


def save_tiny_texture_model(path, model):
    """Write ``model`` as a texture checkpoint (the ``train-texture`` format); returns the path."""
    from animateme.texture.ldm import save_texture_checkpoint

    return save_texture_checkpoint(path, model.autoencoder, model.denoiser, model.layout, model.classes,
                                   model.schedule, {"size": model.size, **(model.train_config or {})},
                                   {"note": "tiny test model"})


def open_mouth(tpl, amount=0.012):
    """The template with its jaw dropped: lower-lip copies and the chin moved down by ``amount``."""
    v = tpl.vertices.astype(np.float64).copy()
    w = np.clip((-0.030 - tpl.coords[:, 1]) / 0.02, 0, 1) * (np.abs(tpl.coords[:, 0]) < 0.05)
    w[tpl.slit_lower] = 1.0
    w[tpl.slit_upper] = 0.0
    v[:, 1] -= amount * w
    return v.astype(np.float32)


def raise_brows(tpl, amount=0.007):
    """Brows and lower forehead moved up (compressing the forehead vertically)."""
    v = tpl.vertices.astype(np.float64).copy()
    y = tpl.coords[:, 1]
    w = np.clip((y - 0.030) / 0.012, 0, 1) * np.clip((0.095 - y) / 0.045, 0, 1)
    v[:, 1] += amount * w
    return v.astype(np.float32)
