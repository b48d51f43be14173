"""The protocol (``delta_hil.dbc``): ``delta_hil.dbc`` is the one DBC file, shipped as a package resource.

This folder is the file people open and edit; installed, it is the resource package ``delta_hil.dbc``
(see ``delta_hil.bus.protocol.DBC_PATH``)."""
