"""The application on top of the nodes: command line, launcher, in-process simulator, checker, plots."""
