"""`dslam demo`: placeholder until its module lands."""


def register(subparsers):
    subparsers.add_parser("demo", help="(not yet available)")
