"""Build of nbf: the Python packages nbf_ext and nbf, and the compiled ops nbf_ext._C.

The extension is built against the torch already installed in the target environment (also
under pip's build isolation, see import_installed_torch): CPU kernels always, CUDA kernels too
when torch has CUDA and nvcc is found. NBF_BUILD_CUDA=1 forces the CUDA kernels, NBF_BUILD_CUDA=0 skips them.
Sources and flags come from csrc/build.json, which CMakeLists.txt reads as well.
"""

import json
import os
import sys
import sysconfig

from setuptools import find_packages, setup

ROOT = os.path.dirname(os.path.abspath(__file__))


def eigen_include_dir():
    """Eigen headers: $EIGEN_INCLUDE_DIR, the cmeel-eigen wheel, or a system install."""
    candidates = [os.environ.get("EIGEN_INCLUDE_DIR", "")]
    for base in {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"], *sys.path}:
        candidates.append(os.path.join(base, "cmeel.prefix", "include", "eigen3"))
    candidates += ["/usr/include/eigen3", "/usr/local/include/eigen3"]
    for path in candidates:
        if path and os.path.isfile(os.path.join(path, "Eigen", "Core")):
            return path
    raise RuntimeError(
        "nbf: Eigen headers not found. `pip install cmeel-eigen`, or `apt-get install libeigen3-dev`, "
        "or set EIGEN_INCLUDE_DIR."
    )


def want_cuda(cuda_home):
    import torch

    flag = os.environ.get("NBF_BUILD_CUDA", "auto").lower()
    if flag in ("0", "false", "no", "off"):
        return False
    if flag in ("1", "true", "yes", "on"):
        if torch.version.cuda is None or cuda_home is None:
            raise RuntimeError("NBF_BUILD_CUDA=1 but torch has no CUDA or nvcc (CUDA_HOME) was not found")
        return True
    return torch.version.cuda is not None and cuda_home is not None


def import_installed_torch():
    """torch of the environment being installed into. Under pip's build isolation (plain
    `pip install .`) sys.path hides that environment's site-packages; sysconfig still names
    them, so the extension is built against the torch the package will run with."""
    try:
        import torch  # noqa: F401
        return
    except ImportError:
        pass
    for key in ("purelib", "platlib"):
        path = sysconfig.get_paths()[key]
        if path not in sys.path:
            sys.path.append(path)
    import torch  # noqa: F401


def extensions():
    try:
        import_installed_torch()
        from torch.utils.cpp_extension import CUDA_HOME, BuildExtension, CppExtension, CUDAExtension
    except ImportError:
        sys.exit(
            "nbf builds its C++/CUDA ops against the torch you have installed: install torch first "
            "(e.g. `pip install torch==2.13.0`), then `pip install --no-build-isolation .`"
        )
    with open(os.path.join(ROOT, "csrc", "build.json")) as fh:
        cfg = json.load(fh)
    sources = cfg["cpu_sources"] + cfg["python_sources"]
    include_dirs = [os.path.join(ROOT, "csrc"), eigen_include_dir()]
    cxx, link = list(cfg["cxx_flags"]), list(cfg["link_flags"])
    if not sys.platform.startswith("linux"):
        # Apple clang / MSVC spell OpenMP differently; without it the CPU kernels run serially.
        cxx, link = [f for f in cxx if f != "-fopenmp"], [f for f in link if f != "-fopenmp"]
    if want_cuda(CUDA_HOME):
        define = "-D" + cfg["cuda_define"]
        ext = CUDAExtension(
            "nbf_ext._C",
            sources + cfg["cuda_sources"],
            include_dirs=include_dirs,
            extra_compile_args={"cxx": cxx + [define], "nvcc": list(cfg["nvcc_flags"]) + [define]},
            extra_link_args=link,
        )
    else:
        ext = CppExtension("nbf_ext._C", sources, include_dirs=include_dirs, extra_compile_args={"cxx": cxx},
                           extra_link_args=link)
    return [ext], {"build_ext": BuildExtension.with_options(use_ninja=True)}


ext_modules, cmdclass = extensions()
setup(
    packages=["nbf_ext"] + find_packages(where="python"),
    package_dir={"nbf_ext": "nbf_ext", "": "python"},
    package_data={"nbf": ["body/assets/*.npz", "body/assets/*.md", "data/assets/*.npz",
                          "data/assets/*.json", "data/assets/*.md", "model/assets/*.pt",
                          "model/assets/*.toml"]},
    include_package_data=True,
    ext_modules=ext_modules,
    cmdclass=cmdclass,
    zip_safe=False,
)
