"""Screened Poisson surface reconstruction (Kazhdan & Hoppe 2013) through Open3D, an optional extra.

Poisson needs consistently oriented normals: run `orient_normals` first when they come from an
unoriented estimator such as MSECNet. Depth 9 is the setting of the MSECNet paper's experiments.
"""
import os

import numpy as np

from msecnet.data import mesh as data_mesh
from msecnet.io import CloudFormatError, atomic_write, coordinate_dtype

from .orient import cloud_and_unit_normals

INSTALL_HINT = "Poisson reconstruction needs Open3D: install it with `pip install msecnet[recon]`"


def open3d_module():
    """Open3D, imported on first use so that the rest of msecnet works without it."""
    try:
        import open3d
    except ImportError as exc:
        raise RuntimeError(f"{INSTALL_HINT} (import failed: {exc})") from exc
    return open3d


def poisson_reconstruct(points, normals, depth=9, trim_quantile=0.0, scale=1.1, linear_fit=False):
    """Mesh the oriented cloud: returns (vertices (v, 3) float64, faces (f, 3) int64, densities (v,)).

    trim_quantile: drop the vertices whose Poisson density (how many samples supported them) is
    below this quantile, with their faces; 0.05-0.1 removes the membranes Poisson stretches over
    holes and open borders.
    """
    pts, nrm = cloud_and_unit_normals(points, normals)
    # Open3D crashes the process (a segfault, or an abort for depth 1) on these instead of raising
    positions = len(np.unique(pts, axis=0))
    if positions < 3:
        raise ValueError(f"Poisson reconstruction needs at least 3 distinct points, got {len(pts)} point(s) "
                         f"at {positions} position(s)")
    if isinstance(depth, bool) or not isinstance(depth, int) or not 2 <= depth <= 16:
        raise ValueError(f"depth must be an integer octree depth in [2, 16], got {depth!r}")
    if not 0.0 <= trim_quantile < 1.0:
        raise ValueError(f"trim_quantile must be in [0, 1), got {trim_quantile!r}")
    o3d = open3d_module()
    # Open3D casts each coordinate to float32 on reading (Execute<float>): centred in float64 first,
    # a georeferenced scan (UTM: ~10 digits) keeps its precision, and the mesh is moved back.
    centre = (pts.min(0) + pts.max(0)) / 2
    cloud = o3d.geometry.PointCloud()
    cloud.points = o3d.utility.Vector3dVector(pts - centre)
    cloud.normals = o3d.utility.Vector3dVector(nrm)
    mesh, densities = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
        cloud, depth=depth, scale=scale, linear_fit=linear_fit)
    densities = np.asarray(densities)
    if trim_quantile > 0 and len(densities):
        low = densities < np.quantile(densities, trim_quantile)
        mesh.remove_vertices_by_mask(low)
        densities = densities[~low]
    return np.asarray(mesh.vertices) + centre, np.asarray(mesh.triangles, dtype=np.int64), densities


def write_mesh(path, vertices, faces, overwrite=False):
    """Write a triangle mesh as binary PLY (float32 vertices, or float64 where float32 would round
    them, as for clouds; int32 triangles), atomically and refusing to replace an existing file
    unless `overwrite=True`, like msecnet.io's writers."""
    vertices = coordinate_dtype(vertices)
    kind = "double" if vertices.dtype == np.float64 else "float"
    vertices = np.ascontiguousarray(vertices, dtype=vertices.dtype.newbyteorder("<"))
    faces = np.asarray(faces)
    if os.path.splitext(os.fspath(path))[1].lower() != ".ply":
        raise ValueError(f"{path}: meshes are written as PLY; name the output *.ply")
    records = np.empty(len(faces), dtype=[("n", "u1"), ("v", "<i4", (3,))])
    records["n"], records["v"] = 3, faces
    header = (f"ply\nformat binary_little_endian 1.0\ncomment written by msecnet\n"
              f"element vertex {len(vertices)}\nproperty {kind} x\nproperty {kind} y\nproperty {kind} z\n"
              f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n")

    def write(f):
        f.write(header.encode("ascii"))
        f.write(vertices.tobytes())
        f.write(records.tobytes())

    atomic_write(path, write, overwrite=overwrite)


def read_mesh(path):
    """Read a triangle mesh: returns (vertices (v, 3) float64, faces (f, 3) int64). OFF, OBJ and PLY
    are read by msecnet.data.mesh (polygons fan-triangulated); other formats (STL...) through Open3D."""
    path = os.fspath(path)
    if os.path.splitext(path)[1].lower() in data_mesh.MESH_EXTENSIONS:
        return data_mesh.read_mesh(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such file")
    mesh = open3d_module().io.read_triangle_mesh(path)
    vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.triangles, dtype=np.int64)
    if len(faces) == 0:
        raise CloudFormatError(f"{path} holds no triangles (unreadable, or a point cloud rather than a mesh)")
    return vertices, faces
