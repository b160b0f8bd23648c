"""The base: artifacts (ids, manifests, atomic writers, verify), zarr reading, the console,
signals, Ray for one command, TensorBoard logs, `esc ls`, kept runs. Imports nothing of esc but
itself.
"""
