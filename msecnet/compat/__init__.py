"""Drop-in replacements for the point-op packages that existing point-cloud code imports
(`from msecnet.compat import pointops`), running on msecnet's CPU and CUDA kernels."""
