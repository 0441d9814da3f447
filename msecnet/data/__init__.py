"""Data: the PCPNet layout and download (`pcpnet`), meshes and PCPNet's sampling recipe (`mesh`),
and the PCPNet-like suite generated from Debian's CGAL meshes (`suite`)."""
