"""The machinery every downstream method shares: the text sensor, the tables of distinct views,
replay with n-step returns, networks batched over seeds, observation encodings, schedules and
the count bonus. Imports the base, pre-training and envs layers."""
