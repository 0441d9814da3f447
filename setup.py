"""Build msecnet and its C++/CUDA extension ``msecnet._C``.

The CPU kernels are always built. The CUDA kernels are added when torch is a CUDA build and a CUDA
toolkit is found, unless ``MSECNET_FORCE_CPU=1``. ``TORCH_CUDA_ARCH_LIST`` picks the GPU targets
(default: Volta to Hopper, PTX for newer cards; from Turing with CUDA 13, which dropped Volta).
"""
import glob
import os
import re
import subprocess

from setuptools import find_packages, setup
from torch.utils import cpp_extension

ROOT = os.path.dirname(os.path.abspath(__file__))


def default_cuda_archs():
    """The GPU targets when TORCH_CUDA_ARCH_LIST is unset: those the toolkit's nvcc builds."""
    try:
        out = subprocess.run([os.path.join(cpp_extension.CUDA_HOME, "bin", "nvcc"), "--version"],
                             capture_output=True, text=True, check=True).stdout
        major = int(re.search(r"release (\d+)\.", out).group(1))
    except (OSError, subprocess.CalledProcessError, AttributeError):  # no nvcc to ask: torch's CUDA
        import torch

        major = int(torch.version.cuda.split(".")[0])
    return ("7.0;" if major < 13 else "") + "7.5;8.0;8.6;8.9;9.0+PTX"


def want_cuda():
    if os.environ.get("MSECNET_FORCE_CPU", "0") == "1":
        return False
    import torch

    return torch.version.cuda is not None and cpp_extension.CUDA_HOME is not None


def extension():
    sources = ["csrc/msecnet.cpp"] + sorted(glob.glob("csrc/cpu/*.cpp"))
    cxx = ["-O3", "-g0", "-fopenmp"]
    macros = []
    if want_cuda():
        if "TORCH_CUDA_ARCH_LIST" not in os.environ:  # asks nvcc only when the caller chose nothing
            os.environ["TORCH_CUDA_ARCH_LIST"] = default_cuda_archs()
        sources += sorted(glob.glob("csrc/cuda/*.cu"))
        macros.append(("MSECNET_WITH_CUDA", None))
        return cpp_extension.CUDAExtension(
            "msecnet._C",
            sources,
            include_dirs=[os.path.join(ROOT, "csrc")],
            define_macros=macros,
            extra_compile_args={"cxx": cxx, "nvcc": ["-O3", "-lineinfo"]},
            extra_link_args=["-fopenmp"],
        )
    return cpp_extension.CppExtension(
        "msecnet._C",
        sources,
        include_dirs=[os.path.join(ROOT, "csrc")],
        define_macros=macros,
        extra_compile_args={"cxx": cxx},
        extra_link_args=["-fopenmp"],
    )


setup(
    name="msecnet",
    version="0.1.0",
    description="MSECNet surface normals for point clouds on hand-written CPU and CUDA kernels",
    packages=find_packages(include=["msecnet", "msecnet.*"]),
    package_data={"msecnet": ["weights/*", "assets/*.xyz", "assets/*.normals"]},
    python_requires=">=3.10",
    install_requires=["torch>=2.4", "numpy", "scipy"],
    extras_require={
        "progress": ["tqdm"],
        "viz": ["matplotlib"],
        "recon": ["open3d"],
        "test": ["pytest", "tqdm", "matplotlib"],
    },
    ext_modules=[extension()],
    cmdclass={"build_ext": cpp_extension.BuildExtension.with_options(use_ninja=True)},
    entry_points={"console_scripts": ["msecnet=msecnet.cli:main"]},
)
