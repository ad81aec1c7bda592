"""The plugins that ship with fencekit, registered through the same entry points as any other."""
