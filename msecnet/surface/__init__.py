"""From normals to surfaces: consistent orientation (`orient_normals`), Poisson reconstruction
(`poisson_reconstruct`, optional extra msecnet[recon]) and pictures (`msecnet.surface.render`,
optional extra msecnet[viz])."""
from .orient import orient_normals
from .reconstruct import poisson_reconstruct, read_mesh, write_mesh

__all__ = ["orient_normals", "poisson_reconstruct", "read_mesh", "write_mesh"]
