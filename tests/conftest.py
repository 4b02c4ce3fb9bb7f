"""Shared pytest fixtures."""
from __future__ import annotations

import pytest
import torch


@pytest.fixture(scope="module")
def one_thread():
    """Run a module's tests with one torch thread (small models: threads only add overhead)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def tpl():
    """The synthetic face template at ~600 vertices (a module may define its own ``tpl``)."""
    from animateme.data.synthetic_face import make_face_template

    return make_face_template(600)


@pytest.fixture(scope="module")
def layout(tpl):
    """The UV layout of ``tpl``."""
    from animateme.texture.uv import layout_for_mesh

    return layout_for_mesh(tpl.vertices, tpl.faces)
