"""Build of the optional compiled model-bank kernel (``llampc.adaptation.kernels._bank_c``).

All project metadata lives in ``pyproject.toml``; this file only declares the C extension.  The
extension is ``optional``: without a working C compiler the package still installs and
``llampc.adaptation`` falls back to its numpy float32 kernel.  With gcc/clang it is compiled with
``-O3 -ffast-math`` and OpenMP when available (retried without OpenMP otherwise).  ``-ffast-math`` is
part of the kernel's float32 arithmetic, not only of its speed: under ``-std=c99`` it is what lets gcc
contract ``a * b + c`` into FMA (the inline atan/sin polynomials are fitted for that) and call glibc's
libmvec SIMD ``tanhf`` on the low-speed path; the model the look-back selects can change with these
flags, so they stay as they are.  No ``-march=native``: AVX-512 and AVX2 are dispatched at run time
inside the C file (``target_clones``), so the built module runs on any x86-64.
"""

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

try:
    from setuptools.errors import CCompilerError, CompileError, LinkError
except ImportError:  # pragma: no cover - old setuptools
    from distutils.errors import CCompilerError, CompileError, LinkError

UNIX_CFLAGS = ["-O3", "-ffast-math", "-fno-strict-aliasing", "-std=c99"]
OPENMP = ["-fopenmp"]


class BuildExt(build_ext):
    """Add gcc-style flags on unix compilers; retry without OpenMP if that fails."""

    def build_extension(self, ext):
        if self.compiler.compiler_type != "unix":
            return super().build_extension(ext)
        base_c, base_l = list(ext.extra_compile_args or []), list(ext.extra_link_args or [])
        try:
            ext.extra_compile_args = base_c + UNIX_CFLAGS + OPENMP
            ext.extra_link_args = base_l + OPENMP
            return super().build_extension(ext)
        except (CCompilerError, CompileError, LinkError):
            self.warn(f"building {ext.name} with OpenMP failed; retrying single-threaded")
            ext.extra_compile_args = base_c + UNIX_CFLAGS
            ext.extra_link_args = base_l
            return super().build_extension(ext)


setup(
    ext_modules=[Extension("llampc.adaptation.kernels._bank_c",
                           sources=["src/llampc/adaptation/kernels/_bank_c.c"], libraries=["m"],
                           optional=True)],
    cmdclass={"build_ext": BuildExt},
)
