"""Build of cosim's optional compiled parts (everything else is in pyproject.toml).

* ``_cosim_philox`` (source ``cosim/network/_philox.c``) evaluates Philox4x64-10 at
  arbitrary stream indices (docs/model.md section 3.4).
* ``_cosim_frames`` (source ``cosim/network/_frames.c``) is the vector engine's frame
  queue with the frame bits drawn as they are needed (docs/model.md section 3.9).

Both are optional: where no C compiler is found the install goes on without them and
cosim computes the very same numbers in numpy, only slower. They are top-level
modules, not ones inside ``cosim``: run from a clone (``python -m pytest``, ``python -m
cosim``), the clone's own ``cosim`` package comes first on ``sys.path`` and holds no
compiled file, and the installed modules are still found. Floating-point contraction
(fused multiply-add) is turned off and fast-math flags are removed, so that frame bits are
computed operation by operation as numpy computes them.
"""

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

_FAST_MATH = {"-ffast-math": None, "-funsafe-math-optimizations": None, "-Ofast": "-O3",
              "-ffinite-math-only": None, "-freciprocal-math": None,
              "-fassociative-math": None, "-fno-signed-zeros": None}
"""Flags that change float results (and link crtfastmath.o, which flushes subnormals to zero
in the whole process on import): removed from the compiler's and linker's commands."""


class BuildExt(build_ext):
    """``build_ext`` for GCC and Clang (nothing changes elsewhere): without fast-math flags
    from ``CFLAGS`` or ``LDFLAGS``, with ``-ffp-contract=off`` (no fused multiply-add) and
    ``-fno-math-errno`` (``sqrt`` vectorises; no value changes)."""

    def build_extensions(self) -> None:
        if self.compiler.compiler_type == "unix":
            for attr in ("compiler_so", "linker_so"):
                cmd = getattr(self.compiler, attr, None)
                if isinstance(cmd, list):
                    cmd[:] = [_FAST_MATH.get(a, a) for a in cmd if _FAST_MATH.get(a, a)]
            for ext in self.extensions:
                ext.extra_compile_args = [*ext.extra_compile_args, "-ffp-contract=off",
                                          "-fno-math-errno"]
        super().build_extensions()


setup(
    cmdclass={"build_ext": BuildExt},
    ext_modules=[
        Extension("_cosim_philox", ["cosim/network/_philox.c"],
                  depends=["cosim/network/_philox.h"], optional=True),
        Extension("_cosim_frames", ["cosim/network/_frames.c"],
                  depends=["cosim/network/_philox.h"], libraries=["m"], optional=True),
    ],
)
