"""One module per `dad_ros` subcommand.

Each module defines ``HELP`` (one line), ``add_arguments(parser)`` and ``run(args) -> int``.
Heavy imports (torch, faiss, rosbags) happen inside ``run`` so ``dad_ros --help`` stays fast.
"""
