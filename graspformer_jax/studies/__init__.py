"""What compares many runs, above ``training`` (one run), ``evaluation`` and ``inference``:
cross-validation (:mod:`.cv`: plan, run, score, report), seed pools (:mod:`.seeds`), ensembles
(:mod:`.ensemble`), sweeps (:mod:`.sweep`), "pretrain, then train" (:mod:`.pretrain`) and the
one small statistics module they share (:mod:`.stats`). Nothing in the package below imports
this layer; the CLIs (``experiments.cv``, ``experiments.sweep``, ``experiments.train``) do.
"""
