"""The emulated CAN bus, a python-can interface of its own (``emulated``): the wire (:mod:`.wire`, compiled), the
bus process's server (:mod:`.server`, compiled) and the client every python-can user opens (:mod:`.client`).
``python -m delta_hil.bus.emulated`` runs one bus (``delta-hil bus``)."""
