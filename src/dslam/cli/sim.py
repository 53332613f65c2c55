"""`dslam sim`: placeholder until its module lands."""


def register(subparsers):
    subparsers.add_parser("sim", help="(not yet available)")
