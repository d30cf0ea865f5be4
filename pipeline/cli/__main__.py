"""``python -m pipeline.cli``: the ``villax`` command."""

from pipeline.cli import main

main()
