"""The application layer: study configuration, the stages behind each command, and the command line."""
