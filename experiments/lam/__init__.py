"""The LAM science experiment: a synthetic world with known actions (``synthetic.py``) and the
experiment that trains LAM variants on it and probes their latents (``science.py``)."""
