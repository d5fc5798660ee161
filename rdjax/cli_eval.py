"""CLI commands of the eval stage (placeholder until the stage lands)."""


def register(subparsers) -> None:
    return None
