"""Build the compiled numeric kernels at install time, all in Cython's pure Python mode: delta_hil/core/kernel.py
(the rig), delta_hil/core/wire.py (the emulated CAN wire), delta_hil/core/hub.py (its bus process's
server), controller/tick.py (the controller's tick) and
delta_hil/app/closedloop.py (the in-process closed loop).

Everything else about the package is in pyproject.toml. The extension is optional: where it cannot be built
(no C compiler, no Python headers) the install still succeeds and the same source runs interpreted;
delta_hil.core.compiled says so in one line when a run starts.
"""
import os

from Cython.Build import cythonize
from setuptools import Extension, setup

KERNELS = [
    Extension(name, [name.replace(".", "/") + ".py"],
              # the compiled floats must be the interpreted ones: no fused multiply-adds, no reassociation
              extra_compile_args=["-O2", "-ffp-contract=off", "-fno-fast-math"], optional=True)
    for name in ("delta_hil.core.kernel", "delta_hil.core.wire", "delta_hil.core.hub", "controller.tick", "delta_hil.app.closedloop")
]

# the kernels are translated and compiled side by side, on every CPU (a clean install builds them all)
setup(ext_modules=cythonize(KERNELS, language_level=3, nthreads=os.cpu_count() or 1, compiler_directives={
    "boundscheck": False, "wraparound": False, "initializedcheck": False, "cdivision": False,
}), options={"build_ext": {"parallel": True}})
