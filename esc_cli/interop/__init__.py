"""Interop: Minari datasets in and out. Imports the base and pre-training.
"""
