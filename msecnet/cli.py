"""The `msecnet` command. Each feature module contributes its subcommands through
`add_commands(subparsers)`; this file only lists them."""
import argparse
import importlib
import sys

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
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).add_commands(sub)
    return parser


def main(argv=None):
    args = build_parser().parse_args(argv)
    try:
        return args.func(args) or 0
    except (ValueError, FileNotFoundError, RuntimeError, OSError) as exc:
        # the full command, as argparse names it in its own errors: "msecnet data sample", not "msecnet data"
        command = " ".join(filter(None, (args.command, getattr(args, "data_command", None))))
        print(f"msecnet {command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
