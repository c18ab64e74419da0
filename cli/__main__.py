"""`python -m camless_cli ...` (and `torchrun ... -m camless_cli train ...`) run the camless command line."""

from camless_cli.app import main

main()
