"""What a command prints on stdout: one human-readable line, or with `--json` one JSON object."""


def add_json_option(parser):
    """Give `parser` (a subcommand's) the `--json` flag that `emit` reads."""
    parser.add_argument("--json", action="store_true",
                        help="print the result as one JSON object on stdout instead of a line of text")


def emit(args, line, result):
    """Print `result` (a dict) as one line of strict JSON (`kbjax.io.strict_json`) if `args.json`,
    else the text `line`."""
    if getattr(args, "json", False):
        from ..io import strict_json

        line = strict_json(result)
    print(line, flush=True)
