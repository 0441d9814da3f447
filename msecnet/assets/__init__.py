"""Data shipped with the package: one example cloud for the quick start.

`bull100k`: 100 000 points sampled from CGAL's `bull.off` mesh (Debian's libcgal-demo) with the
PCPNet-like suite's recipe (`msecnet data sample`), with its ground-truth face normals. It is one
of the suite's test shapes, never trained on."""
import os

HERE = os.path.dirname(os.path.abspath(__file__))


def example_cloud():
    """Path of the bundled example cloud (.xyz; the ground-truth normals sit beside it)."""
    return os.path.join(HERE, "bull100k.xyz")


def example_normals():
    """Path of the example cloud's ground-truth normals (.normals, one unit vector per line)."""
    return os.path.join(HERE, "bull100k.normals")
