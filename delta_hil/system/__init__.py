"""What every process of the project uses from its operating system: real-time set-up, start-up, atomic files,
the compiled-or-interpreted choice of the kernels, the host's load, running statistics. Imports nothing of the
project but its error tree."""
