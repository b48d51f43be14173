"""The build of the controller's tick kernel (:mod:`controller.tick`) this process uses: compiled, or its source
interpreted (see :mod:`delta_hil.system.compiled`)."""
from delta_hil.system.compiled import choose

#: the module :class:`controller.loop.Controller` and the GPI observer run on
tick = choose("controller.tick")
