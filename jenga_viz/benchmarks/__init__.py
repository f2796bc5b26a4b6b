"""One module per ``jenga-viz bench TARGET``: ``add_arguments(parser)`` and ``run(args)``."""
