"""Tools built on the fencekit core: the paper's experiment, the benchmarks, the UR emulator.

Shipped as the package `fencekit_tools`. Each tool adds its command to the CLI through
the `register_commands` hook of its own entry point; the core never imports a tool.
"""
