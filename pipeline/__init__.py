"""villax-pipeline: robot logs and human video -> episode store -> quality -> mixtures -> LAM -> labels."""

__version__ = "0.1.0"
