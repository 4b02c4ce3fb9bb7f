"""animateme.mesh: mesh I/O, validation, spirals and the down/up-sampling template hierarchy."""
from animateme.mesh.io import read_mesh, read_ply_vertices, validate_mesh, write_mesh
from animateme.mesh.spirals import compute_spirals
from animateme.mesh.template import Template, topology_hash

__all__ = [
    "read_mesh",
    "read_ply_vertices",
    "write_mesh",
    "validate_mesh",
    "compute_spirals",
    "Template",
    "topology_hash",
]
