"""The argument parser of the user-facing scripts: a bad flag is one line on stderr, exit 2.

argparse's own parser prints the whole usage block (15 lines for match.py) before the message,
which buries the one line that says what is wrong. The scripts' other refusals ("error: cannot
decode x.png as an image") are single lines, so flag errors are made to look the same.
"""
from __future__ import annotations

import argparse


class OneLineErrorParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose ``error`` prints one line and points at ``--help``.

    Sub-parsers made by ``add_subparsers().add_parser`` are of this class too.
    """

    def error(self, message: str):  # argparse calls this for every parsing and p.error() failure
        self.exit(2, f"error: {message} (see {self.prog} --help)\n")
