"""Evaluation: replay sessions, score estimates against the simulation truth, write reports.

This is the one package (with the tests) that may read ground truth: ``/truth/*`` topics and the
``truth`` metadata record (the no-leak rule, docs/conventions.md §7). Everything it scores is
produced from sensor topics alone.

Modules
-------
perception
    Metrics of the depth perception (joint error, confidence AUROC, ambiguity shares), pure numpy.
replay
    Runs a depth-to-pose estimator over a session's depth frames and pairs its output with truth.
figures
    Plots of the perception run (the paper's Fig. 3 per frame, α against error).
report
    ``metrics.json`` written section by section, and the resolved ``config.toml``.
run
    ``handctl eval``: options, the run and its outputs, in one call.
"""
