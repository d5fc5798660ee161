"""CLI commands of the train stage (placeholder until the stage lands)."""


def register(subparsers) -> None:
    return None
