"""Build of mcube's compiled kernels (everything else is in pyproject.toml).

The kernels are plain C99 (src/mcube/native/*.c), compiled once by
``pip install`` with the platform's C compiler and loaded with ctypes: no
compilation at run time, no NumPy C-API (so no ABI tie to one NumPy), and
every call releases the GIL. See src/mcube/native/__init__.py for why.
"""
import glob

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

SOURCES = sorted(glob.glob("src/mcube/native/*.c"))


class BuildNative(build_ext):
    """Compiler flags by compiler family; never ``-ffast-math`` or FMA contraction:
    the self-intersection test's exact predicates need plain IEEE double arithmetic."""

    def build_extensions(self):
        if self.compiler.compiler_type == "msvc":
            args = ["/O2", "/fp:precise"]
        else:
            # (-fno-math-errno: sqrt without the errno branch; IEEE results unchanged)
            args = ["-O3", "-std=c99", "-ffp-contract=off", "-fno-strict-aliasing", "-fvisibility=hidden",
                    "-fno-math-errno", "-Wall", "-Wno-unused-function"]
        for ext in self.extensions:
            ext.extra_compile_args = args
        super().build_extensions()


setup(
    ext_modules=[Extension("mcube.native._kernels", sources=SOURCES, depends=glob.glob("src/mcube/native/*.h"))],
    cmdclass={"build_ext": BuildNative},
)
