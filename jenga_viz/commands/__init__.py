"""One module per ``jenga-viz`` subcommand: ``add_arguments(parser)`` and ``run(args)``."""
