"""Runners: Ray's finetune groups, the scheduler, `esc study` and `esc pipeline`. Imports every
layer below.
"""
