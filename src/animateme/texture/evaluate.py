"""Evaluation of a texture model on held-out animations (the "texture" section of the report).

For every held-out animation of a textured CoMA-layout dataset (the texture model's own
train/test split, which is the geometry preparation's: same subjects, same expression signal) the
model samples ``samples`` texture animations from the ground truth's neutral texture and
expression signal, with the geometry's sampler (consistent noise; DDIM trajectory by default for
CPU time), and :func:`animateme.texture.metrics.texture_scores` compares them with the ground
truth on the texels the mesh uses (face + mouth interior): PSNR per animation (mean over frames
1..K-1, frame 0 being the given neutral; mean ± std over animations) and per frame, temporal
flicker against the ground truth's, PSNR of the apex on the dynamic texels.
References of the same run: the autoencoder's reconstruction of the ground truth (the ceiling of
any latent model), "neutral copy" (every frame = the neutral texture: no change at all; exact on
every texel and frame that does not change) and the neutral copy through the autoencoder (no
change at the model's own ceiling: what an LDM that ignores the expression would score).
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

import numpy as np

from ..diffusion.samplers import FEW_STEP_SAMPLERS
from ..diffusion.settings import SamplingSettings
from ..errors import AnimateMeError
from ..expression import reorder_classes

__all__ = ["evaluate_texture", "load_eval_texture_data", "DEFAULT_SAMPLER", "DEFAULT_STEPS"]

DEFAULT_SAMPLER = "ddim"
DEFAULT_STEPS = 25


def load_eval_texture_data(model, data_root, texture_root=None):
    """The textured dataset prepared with the texture model's training settings (frames, size,
    alignment, split, scaling), so its held-out animations are the model's."""
    from .train import TextureTrainConfig, load_texture_data

    root = Path(data_root)
    if not root.is_dir():
        raise AnimateMeError(f"{root}: expected a CoMA-layout dataset folder with textures "
                             "(`animateme synth-texture DIR` adds them to synthetic data), found no such folder")
    tc = dict(model.train_config or {})
    cfg = TextureTrainConfig.from_dict({k: v for k, v in tc.items() if k not in ("device",)})
    cfg.size = model.size
    td = load_texture_data(root, cfg, texture_root=texture_root)
    missing = [c for c in td.classes if c not in model.classes]
    if missing:
        raise AnimateMeError(f"{root}: expected the texture model's expression classes, found also "
                             f"{', '.join(missing)}")
    return td


def evaluate_texture(checkpoint, data, *, texture_root=None, samples: int = 1, sampler: str = DEFAULT_SAMPLER,
                     steps: int | None = DEFAULT_STEPS, branch_step: int | None = None, seed: int = 0,
                     max_items: int | None = None, device=None,
                     progress: Callable[[str, int, int], None] | None = None, anchor: bool = True) -> dict:
    """Evaluate the texture model ``checkpoint`` (path, None = shipped, or a TextureModel) on the
    held-out animations of ``data`` (a textured CoMA-layout folder, or a prepared
    :class:`~animateme.texture.train.TextureData`); ``branch_step`` None: the generator's default
    (:func:`~animateme.texture.generate.default_texture_branch_step`, 800 of 1000); ``anchor``:
    the neutral anchor (:class:`~animateme.texture.pipeline.TexturePipeline`, default on). Returns
    the JSON-ready report section."""
    import torch

    from .generate import _load_model
    from .pipeline import TexturePipeline
    from .ldm import SHIPPED_TEXTURE_MODEL
    from .metrics import texture_scores
    from .uv import UVRaster

    t_start = time.perf_counter()
    if samples < 1:
        raise AnimateMeError(f"texture samples: expected >= 1, found {samples}")
    model = _load_model(checkpoint, device)
    pipe = TexturePipeline.from_model(model)
    settings = pipe.resolve(SamplingSettings(sampler, steps if sampler in FEW_STEP_SAMPLERS else None,
                                             branch_step, anchor=anchor))  # before any sampling
    branch_step = settings.branch_step
    ck_name = (str(checkpoint) if isinstance(checkpoint, (str, Path)) else
               SHIPPED_TEXTURE_MODEL if checkpoint is None else "object")
    td = data if hasattr(data, "textures") else load_eval_texture_data(model, data, texture_root)
    if td.textures.shape[2] != model.size:
        raise AnimateMeError(f"texture data: expected {model.size}px textures (the model's), found "
                             f"{td.textures.shape[2]}px")
    te = td.test_indices
    if max_items is not None:
        te = te[: int(max_items)]
    if te.size == 0:
        raise AnimateMeError("texture data: expected held-out animations, found none")
    gt = td.textures[te]                                              # [A,K,H,W,3]
    A, K = gt.shape[:2]
    sig = reorder_classes(td.signal[te], td.classes, model.classes)
    lab = reorder_classes(td.label[te], td.classes, model.classes)
    used = UVRaster(model.layout, model.size).covered                 # face + mouth interior
    preds = np.empty((A, samples) + gt.shape[1:], np.uint8)
    t0 = time.perf_counter()
    for j in range(A):
        preds[j] = pipe(gt[j, 0], sig[j], lab[j], samples=samples, settings=settings, seed=seed + int(te[j]))
        if progress:
            progress("texture", j + 1, A)
    t_sample = time.perf_counter() - t0
    with torch.inference_mode():
        ae = model.autoencoder
        rec = np.concatenate([ae.decode_latents(ae.encode_images(gt[j], device=model.device)) for j in range(A)])
    rec = rec.reshape(gt.shape)
    # PSNR of an animation: mean over frames 1..K-1 (frame 0 is the given neutral texture)
    scores = texture_scores(preds, gt, used, skip_first=True)
    ceiling = texture_scores(rec, gt, used, skip_first=True)
    copy = texture_scores(np.repeat(gt[:, :1], K, 1), gt, used, skip_first=True)
    # the same "no change" through the autoencoder (every frame = the model's own frame 0): the
    # static reference at the model's ceiling, which an LDM that adds no expression change matches
    copy_ae = texture_scores(np.repeat(rec[:, :1], K, 1), gt, used, skip_first=True)

    def ref(sc):
        return {"psnr_db": sc["psnr"], "psnr_per_frame_db": sc["psnr_per_frame"], "psnr_dynamic_db": sc["psnr_dynamic"],
                "flicker": sc["flicker"], "flicker_ratio": sc["flicker_ratio"]}


    return {
        "checkpoint": ck_name, "data": "given" if hasattr(data, "textures") else str(data),
        "test_animations": int(A), "test_subjects": sorted({n.split("/")[0] for n in np.asarray(td.names)[te]}),
        "frames": int(K), "texture_size": int(model.size), "samples_per_item": int(samples),
        "sampler": sampler, "steps": int(steps) if sampler in FEW_STEP_SAMPLERS and steps else model.schedule.num_steps,
        "branch_step": int(branch_step), "anchor": bool(settings.anchored), "seed": int(seed), "mask": "texels the mesh uses (face + mouth interior)",
        "psnr_frames": "1..K-1 (frame 0 is the given neutral texture)",
        "psnr_db": scores["psnr"], "psnr_per_frame_db": scores["psnr_per_frame"],
        "psnr_late_db": scores["psnr_late"], "psnr_dynamic_db": scores["psnr_dynamic"],
        "change_corr": scores["change_corr"], "flicker": scores["flicker"], "flicker_gt": scores["flicker_gt"],
        "flicker_ratio": scores["flicker_ratio"],
        "autoencoder_ceiling": ref(ceiling), "neutral_copy": ref(copy), "neutral_copy_autoencoded": ref(copy_ae),
        "seconds_per_animation": t_sample / (A * samples),
        "total_seconds": time.perf_counter() - t_start,
    }
