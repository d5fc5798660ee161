"""CLI commands of the data stage (placeholder until the stage lands)."""


def register(subparsers) -> None:
    return None
