"""One module per ``needle-console`` subcommand (``add_arguments`` + ``main``)."""
