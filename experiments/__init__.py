"""The experiments: the command line (`run.py`), its stages (`pipeline.py`, with the learner's
loop in `learner_loop.py`), presets, sweeps, the paper's tables and the robosuite evaluation,
as the package `experiments`.

Scripts run as `python experiments/run.py ...` from the repository root; they import each other
as `experiments.<module>`, which the editable install (pyproject.toml) puts on the path.
"""
