"""fencekit's pytest plugin: makes the conformance kit's assertions readable.

Loaded by pytest through the `pytest11` entry point of every fencekit install. It imports
nothing heavy and does nothing until a test uses `fencekit.testing`.
"""
