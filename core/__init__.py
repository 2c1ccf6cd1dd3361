"""Shared core: frames and SE(3) helpers, camera models, the session format, GAPart classes.

Nothing here imports a stage; every stage imports from here.
"""
