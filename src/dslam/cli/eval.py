"""`dslam eval`: placeholder until its module lands."""


def register(subparsers):
    subparsers.add_parser("eval", help="(not yet available)")
