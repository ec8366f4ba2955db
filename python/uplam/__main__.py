"""``python -m uplam`` runs the CLI."""

from uplam._console import main

main()
