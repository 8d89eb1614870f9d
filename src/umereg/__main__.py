"""``python -m umereg`` runs the command line."""

from umereg.cli import main

main()
