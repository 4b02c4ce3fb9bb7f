"""animateme: 4D facial expressions via diffusion models on meshes (AnimateMe, ECCV 2024).

Data flows one way: sequences -> prepare -> template hierarchy -> train -> checkpoint
-> consistent-noise sampling -> animation -> export / evaluate.
"""
from __future__ import annotations

__version__ = "0.1.0"

from .errors import AnimateMeError  # noqa: F401


def generate(*args, **kwargs):
    """Generate expression animations; see :func:`animateme.generation.generate`."""
    from .generation import generate as _generate

    return _generate(*args, **kwargs)


def __getattr__(name):
    # the pipelines, imported on first use (torch and diffusers load lazily)
    if name == "GeometryPipeline":
        from .pipelines import GeometryPipeline

        return GeometryPipeline
    if name == "TexturePipeline":
        from .texture.pipeline import TexturePipeline

        return TexturePipeline
    raise AttributeError(f"module 'animateme' has no attribute {name!r}")
