"""The `msecnet` command. Each feature module contributes its subcommands through
`add_commands(subparsers)`; this file only lists them."""
import argparse
import importlib
import sys
import warnings

# module -> the subcommands it adds
COMMAND_MODULES = [
    "msecnet.inference.commands",  # predict (before evaluation, whose fallback predict it replaces)
    "msecnet.data.commands",  # data download-pcpnet | make-suite | fetch-meshes | sample
    "msecnet.evaluation.commands",  # evaluate
    "msecnet.surface.commands",  # orient, reconstruct, render
    "msecnet.training.commands",  # train, export-weights
]


def build_parser():
    parser = argparse.ArgumentParser(
        prog="msecnet",
        description="Surface normals for 3D point clouds with MSECNet (Xiu et al., ACM MM 2023), "
                    "plus the data, evaluation and surface tools around it.")
    from . import __version__
    parser.add_argument("--version", action="version", version=f"msecnet {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).add_commands(sub)
    return parser


def main(argv=None):
    args = build_parser().parse_args(argv)
    # the full command, as argparse names it in its own errors: "msecnet data sample", not "msecnet data"
    command = "msecnet " + " ".join(filter(None, (args.command, getattr(args, "data_command", None))))
    with warnings.catch_warnings():  # one line each, as the errors, not Python's source-line form
        warnings.showwarning = lambda message, *_: print(f"{command}: warning: {message}", file=sys.stderr)
        try:
            return args.func(args) or 0
        except (ValueError, FileNotFoundError, RuntimeError, OSError) as exc:
            print(f"{command}: error: {exc}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            print(f"{command}: interrupted", file=sys.stderr)
            return 130


if __name__ == "__main__":
    sys.exit(main())
