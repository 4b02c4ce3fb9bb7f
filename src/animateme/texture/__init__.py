"""animateme.texture: the paper's §4.2 textured extension.

- :mod:`.uv` — UV layout of the face topology (+ the mouth-interior fill and atlas), rasterising
  per-vertex values into UV;
- :mod:`.synth` — procedural per-subject albedo textures whose appearance follows each frame's
  geometry (wrinkles from strain, mouth interior and teeth from the opening); PNG writer/reader;
- :mod:`.autoencoder` — a small KL autoencoder (diffusers ``AutoencoderKL``, from scratch);
- :mod:`.ldm` — the latent diffusion denoiser (diffusers ``UNet2DConditionModel``; neutral latent
  concatenated, label/intensity by cross-attention) and checkpoints;
- :mod:`.train` — ``train_texture`` (autoencoder, then LDM one frame at a time);
- :mod:`.pipeline` — ``TexturePipeline`` (autoencoder + denoiser + schedule -> texture sequences,
  with the geometry's consistent noise sampler);
- :mod:`.generate` — ``sample_textures`` (the pipeline's call) and ``generate_textured``
  (textured OBJ+MTL+PNG, flipbook GLB, MP4);
- :mod:`.metrics` — ``texture_metrics`` (PSNR per frame, temporal flicker), ``texture_scores``;
- :mod:`.evaluate` — ``evaluate_texture`` (the evaluation report's "texture" section).

The shipped texture model (``animateme/assets/animateme_texture.pt``, trained on the built-in
synthetic faces) is what ``load_texture_model(None)`` and ``animateme generate --texture`` use.

``diffusers`` is needed only for the models; it is imported lazily.
"""
from __future__ import annotations

__all__ = ["TexturePipeline", "generate_textured", "sample_textures", "train_texture", "texture_metrics", "texture_scores",
           "synthesize_textures", "synthesize_texture_dataset", "read_texture_sequence",
           "load_texture_model", "export_texture_model", "shipped_texture_checkpoint", "layout_for_mesh",
           "evaluate_texture"]


def __getattr__(name):
    if name in ("generate_textured", "sample_textures"):
        from . import generate as m
    elif name == "TexturePipeline":
        from . import pipeline as m
    elif name == "train_texture":
        from . import train as m
    elif name in ("texture_metrics", "texture_scores"):
        from . import metrics as m
    elif name == "evaluate_texture":
        from . import evaluate as m
    elif name in ("synthesize_textures", "synthesize_texture_dataset", "read_texture_sequence"):
        from . import synth as m
    elif name in ("load_texture_model", "export_texture_model", "shipped_texture_checkpoint"):
        from . import ldm as m
    elif name == "layout_for_mesh":
        from . import uv as m
    else:
        raise AttributeError(f"module 'animateme.texture' has no attribute {name!r}")
    return getattr(m, name)
