"""The camless command line (Typer). Parses, validates, calls camless_wild, prints."""
