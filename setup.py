"""Build the compiled numeric kernels at install time, all in Cython's pure Python mode: delta_hil/model/kernel.py
(the rig), delta_hil/bus/emulated/wire.py (the emulated CAN wire), delta_hil/bus/emulated/server.py (its bus process's
server), controller/tick.py (the controller's tick), delta_hil/app/closedloop.py (the in-process closed loop) and
delta_hil/app/passive.py (the conformance checker's pass over frames).

Everything else about the package is in pyproject.toml. The extension is optional: where it cannot be built
(no C compiler, no Python headers) the install still succeeds and the same source runs interpreted;
delta_hil.system.compiled says so in one line when a run starts.

Beside each extension the build writes its record, NAME.so.sha256 (sha256sum's format): delta_hil.system.compiled
loads an extension only when the file matches it, so a file cut short falls back to the source instead of ending the
process with SIGBUS.
"""
import hashlib
import os
from pathlib import Path

from Cython.Build import cythonize
from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

KERNELS = [
    Extension(name, [name.replace(".", "/") + ".py"],
              # the compiled floats must be the interpreted ones: no fused multiply-adds, no reassociation
              extra_compile_args=["-O2", "-ffp-contract=off", "-fno-fast-math"], optional=True)
    for name in ("delta_hil.model.kernel", "delta_hil.bus.emulated.wire", "delta_hil.bus.emulated.server", "controller.tick", "delta_hil.app.closedloop",
                 "delta_hil.app.passive")
]


class RecordedBuildExt(build_ext):
    """build_ext that writes each extension's build record beside it, where it is built and where it is copied to
    (an in-place or editable build)."""

    def run(self) -> None:
        super().run()
        build_py = self.get_finalized_command("build_py")
        for ext in self.extensions:
            filename = self.get_ext_filename(self.get_ext_fullname(ext.name))
            package = ext.name.rpartition(".")[0]
            built = [Path(self.build_lib, filename)]
            if self.inplace:
                built.append(Path(build_py.get_package_dir(package), Path(filename).name))
            for so in built:
                if so.exists():
                    so.with_name(so.name + ".sha256").write_text(f"{hashlib.sha256(so.read_bytes()).hexdigest()}  {so.name}\n")


# the kernels are translated and compiled side by side, on every CPU (a clean install builds them all)
setup(ext_modules=cythonize(KERNELS, language_level=3, nthreads=os.cpu_count() or 1, compiler_directives={
    "boundscheck": False, "wraparound": False, "initializedcheck": False, "cdivision": False,
}), cmdclass={"build_ext": RecordedBuildExt}, options={"build_ext": {"parallel": True}})
