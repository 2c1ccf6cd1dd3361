"""The pipeline: every stage in order, skipping the current ones. The only package that imports
every stage (capture's synthetic camera, recon, gt_tools, eval).

``run`` (pipeline/run.py) brings a session's outputs up to date, ``run_demo`` (pipeline/demo.py)
captures a synthetic session and runs it, ``stamps`` decides which stages are current.
"""
