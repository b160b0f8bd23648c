"""Pre-training: the 150 domains and their uniform-random rollouts, `esc collect`, the VAE, the
successor features and the embodied set. Imports the base.
"""
