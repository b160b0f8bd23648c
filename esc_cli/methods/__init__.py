"""The downstream methods, one file each, and their registry (:mod:`esc_cli.methods.registry`).
Imports the base, pre-training, envs and rl layers."""
