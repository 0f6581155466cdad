"""The command layer: `qfleet` and its subcommands, argparse and text only.
Each command is deploy/cli/NAME.py: it parses, calls into job/, tools/ or the
foundations, and turns a refusal into one line and exit 2. main.py is the
parser and the dispatch; spine.py what every command shares."""
