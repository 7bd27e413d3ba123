"""``imagine reproduce``: the method's evaluation end to end on the held-out sequence.

Modules: ``scenes`` (difficulty and scene selection), ``study`` (one scene's planning study, run
in worker processes), ``stats`` (paired aggregates, bootstrap intervals, targets), ``report``
(Markdown, figures, the docs section) and ``run`` (the orchestration, caching and timing).
"""
