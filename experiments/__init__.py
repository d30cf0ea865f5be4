"""Experiments run on demand (scripts here, their code in sub-packages), outside the pipeline and the model library."""
