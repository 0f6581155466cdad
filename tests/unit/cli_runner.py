"""One subcommand run as `qfleet NAME ARGV...` would run it, with its exit status and output."""

import argparse


def run_command(capsys, add_parser, name: str, *argv: str) -> tuple[int, str, str]:
    parser = argparse.ArgumentParser(prog="qfleet")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args([name, *argv])
    code = args.func(args)
    out, err = capsys.readouterr()
    return code, out, err


def usage_error(capsys, cli, command: str, *argv) -> str:
    """What `cli(*argv)` writes when it refuses its input: it must exit 2 with one line, "qfleet COMMAND: ..."."""
    assert cli(*argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"qfleet {command}: "), err
    return err
