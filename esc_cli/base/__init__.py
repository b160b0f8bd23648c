"""The base: artifacts (ids, manifests, atomic writers, verify), zarr reading, the console,
signals, Ray sessions, TensorBoard logs, `esc ls`, kept runs. Imports nothing of esc but
itself.
"""
