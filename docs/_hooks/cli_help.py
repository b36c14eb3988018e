"""MkDocs hook: put the `nejax` command's current `--help` texts into the CLI page.

A line `<!-- nejax-help COMMAND -->` (or `<!-- nejax-help -->` for the top level) is
replaced by the help that `nejax COMMAND --help` prints, built from
`nejax._cli.cli.build_parser()` at 78 columns, so the page cannot fall behind the parser.
"""

import os
import re


MARKER = re.compile(r"^<!-- nejax-help ?(?P<command>[a-z]*) -->$", re.M)


def _help(command: str) -> str:
    from nejax._cli.cli import build_parser

    columns = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = "80"  # argparse wraps at COLUMNS - 2, a code block's width
    try:
        parser = build_parser()
        if command:
            if command not in parser.commands:
                raise ValueError(f"cli.md: `nejax {command}` is not a command of nejax")
            parser = parser.commands[command]
        text = parser.format_help()
    finally:
        if columns is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = columns
    return f"```text\n$ nejax {command + ' ' if command else ''}--help\n{text.rstrip()}\n```"


def on_page_markdown(markdown, page, config, files):
    if MARKER.search(markdown) is None:
        return markdown
    return MARKER.sub(lambda m: _help(m.group("command")), markdown)
