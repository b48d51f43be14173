"""The build of the controller's tick kernel (:mod:`controller.tick`) this process uses: compiled, or its source
interpreted (see :mod:`delta_hil.core.compiled`)."""
from delta_hil.core.compiled import choose

#: the module :class:`controller.loop.Controller` and the GPI observer run on
tick = choose("controller.tick")
