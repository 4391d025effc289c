"""The ``nbf`` command line: the only code that reads argparse.

One module per command (``data``, ``demo``, ``fit``, ``train``, ``eval``, ``export``), each
with ``add_parser(subparsers)``, which registers the command and stores its handler in
``func``; a new command is such a module and one line in :func:`build_parser`. The handlers
turn the parsed arguments into the library's keyword arguments or options. Heavy imports
happen inside handlers so that ``nbf --help`` stays fast.

Errors. A user's mistake raises one of ``nbf.errors``' exceptions (or a FileNotFoundError);
:func:`main` prints it as one line, ``nbf <command>: <what is wrong and how to fix it>``, and
returns 2, as it does for a usage error argparse finds. Where the exception names the Python
parameter at fault (``err.arg``), the line names the command's flag instead. Any other
exception is a bug and keeps its traceback. Ctrl-C prints one line and returns 130.
"""

from __future__ import annotations

import argparse
import re
import sys
from typing import List, Optional

from . import data, demo, eval, export, fit, train
from .eval import EVAL_ABLATIONS, EVAL_SEARCHES, EVAL_SETTINGS
from .fit import FIT_KEYPOINTS, FIT_SCHEDULES, FIT_STARTS

__all__ = ["EVAL_ABLATIONS", "EVAL_SEARCHES", "EVAL_SETTINGS", "FIT_KEYPOINTS", "FIT_SCHEDULES",
           "FIT_STARTS", "build_parser", "main", "user_message"]

# the Python parameter names (nbf.errors.NBFError.arg) whose flag has another name
_ARG_TO_DEST = {"schedule": "fit_schedule", "options": "fit_option", "out_dir": "out"}


class _Parser(argparse.ArgumentParser):
    """argparse with usage errors on one line (``nbf fit: ...``), exit 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: {_one_line(message)} (see {self.prog} --help)\n")


class _Version(argparse.Action):
    """``nbf --version``: the package's version and the renderer's build, then exit."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS,
                 help="print nbf's version and the renderer's build, then exit"):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        import nbf
        import nbf_ext

        if not nbf_ext.has_extension():
            build = "pure-PyTorch reference only (the compiled kernels did not load)"
        elif nbf_ext.has_cuda_kernels():
            build = "CPU and CUDA kernels"
        else:
            build = "CPU kernels (built without CUDA)"
        print(f"nbf {nbf.__version__}; renderer: {build}")
        parser.exit(0)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="nbf", description="3D-aware Neural Body Fitting (3DNBF) tools")
    parser.add_argument("--version", action=_Version)
    sub = parser.add_subparsers(dest="command", required=True)
    for command in (data, demo, fit, train, eval, export):
        command.add_parser(sub)
    return parser


def _one_line(text: str) -> str:
    return re.sub(r"\s*\n\s*", " ", str(text).strip())


def _subparser(parser: argparse.ArgumentParser, args) -> argparse.ArgumentParser:
    """The (sub)parser of the command ``args`` ran, e.g. ``nbf data synth``'s."""
    for dest in ("command", "data_command"):
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        name = getattr(args, dest, None)
        if not subs or name not in subs[0].choices:
            break
        parser = subs[0].choices[name]
    return parser


def user_message(err: BaseException, parser: argparse.ArgumentParser) -> str:
    """``err`` on one line, the parameter it names (``err.arg``) replaced by the flag that
    sets it in ``parser``'s command."""
    text = _one_line(err)
    arg = getattr(err, "arg", None)
    if arg and text.startswith(arg) and text[len(arg):len(arg) + 1] in (" ", ":"):
        dest = _ARG_TO_DEST.get(arg, arg)
        for a in parser._actions:
            longs = [o for o in a.option_strings if o.startswith("--")]
            if a.dest == dest and longs:
                return longs[0] + text[len(arg):]
    return text


def main(argv: Optional[List[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)  # for reports that quote it
    command = _subparser(parser, args)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(f"{command.prog}: interrupted", file=sys.stderr)
        return 130
    except Exception as err:
        from nbf.errors import NBFError

        if isinstance(err, (NBFError, FileNotFoundError)):  # the user's mistake, not a bug
            print(f"{command.prog}: {user_message(err, command)}", file=sys.stderr)
            return 2
        raise


if __name__ == "__main__":
    sys.exit(main())
