"""Build the compiled numeric kernels (delta_hil/core/kernel.py: the rig; controller/tick.py: the controller's tick;
delta_hil/app/closedloop.py: the in-process closed loop; all in Cython's pure Python mode) at install time.

Everything else about the package is in pyproject.toml. The extension is optional: where it cannot be built
(no C compiler, no Python headers) the install still succeeds and the same source runs interpreted;
delta_hil.core.compiled says so in one line when a run starts.
"""
from Cython.Build import cythonize
from setuptools import Extension, setup

KERNELS = [
    Extension(name, [name.replace(".", "/") + ".py"],
              # the compiled floats must be the interpreted ones: no fused multiply-adds, no reassociation
              extra_compile_args=["-O2", "-ffp-contract=off", "-fno-fast-math"], optional=True)
    for name in ("delta_hil.core.kernel", "controller.tick", "delta_hil.app.closedloop")
]

setup(ext_modules=cythonize(KERNELS, language_level=3, compiler_directives={
    "boundscheck": False, "wraparound": False, "initializedcheck": False, "cdivision": False,
}))
