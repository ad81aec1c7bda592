"""fencekit's conformance kit for plugin authors: hypothesis strategies and one check per kind."""
