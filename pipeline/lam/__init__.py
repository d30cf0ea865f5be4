"""LAM training on a built mixture: the pipeline's side of ``villax_models.lam.train`` (``job.py``)."""
