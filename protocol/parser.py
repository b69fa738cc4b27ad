"""The command-line parser of every process and tool: a refused flag is one line.

argparse answers a bad value with the whole usage first (about 30 lines for spawn, the world
and the agent), and the one line that says what is wrong comes last.  Here it is that line
alone, with the program's name, exit code 2 as before, and a pointer to ``--help``.
"""

from __future__ import annotations

import argparse
from typing import NoReturn


class Parser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose errors are one line: ``PROG: MESSAGE (--help ...)``;
    its subcommands' parsers are of this class too."""

    def __init__(self, *args, **kwargs) -> None:  # noqa: ANN002, ANN003 (argparse's own)
        super().__init__(*args, **kwargs)
        self.register("action", "parsers", _SubParsers)

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: {message} (--help lists the flags)\n")


class _SubParsers(argparse._SubParsersAction):
    """Subcommands made with :class:`Parser`, so that their errors are one line as well."""

    def __init__(self, *args, **kwargs) -> None:  # noqa: ANN002, ANN003 (argparse's own)
        kwargs.setdefault("parser_class", Parser)
        super().__init__(*args, **kwargs)
