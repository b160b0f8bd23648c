"""Analysis: statistics, the paper's claims, run labels, eval's verdict rule, reports (`esc
eval`) and `esc diagnose`. Imports the layers below.
"""
