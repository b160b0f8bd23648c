"""Downstream: the tasks, the text sensor, the tables and replay, the networks batched over
seeds, the hyperparameters, protocol and variants, the agents' targets and `esc finetune`'s
loop. Imports the base and pre-training.
"""
