"""The command layer: `qfleet` and its subcommands, argparse and text only.
Each command parses, calls into job/, tools/ or the foundations, and turns
a refusal into one line and exit 2 (main.py holds the spine)."""
