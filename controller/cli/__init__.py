"""The command line: the entry point, the robot config, one module per subcommand."""
